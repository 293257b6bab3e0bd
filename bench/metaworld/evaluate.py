"""Closed-loop Meta-World evaluation of a policy served by `robofl serve`, through the
unmodified openpi-client.

    MUJOCO_GL=osmesa python evaluate.py --port 8000 --tasks a-v3,b-v3 [--trials 10]
        [--seed 1000] [--image 64] [--max-steps 200]

Held-out variations come from `metaworld.MT1(task, seed)` with a seed disjoint from the
generator's. Each step's view is rendered as the generator renders it (same camera, size
and fast mode), fitted to the server's announced image shape with
`openpi_client.image_tools.resize_with_pad`, and sent with the raw 39-d state and the
task's instruction; the view `history_stride` steps earlier goes as `<key>_past`. Each
action chunk is executed open-loop for `--execute` steps (default: half the chunk). An
episode succeeds if any step reports success. Trial i is variation i of the task's held-out
variations; with `--reconnect` each trial opens its own connection, so the server's
per-connection noise stream starts afresh and every policy meets the same noise on the same
trial (paired evaluation). Prints one JSON line per task: successes, trials, and each
trial's outcome (0/1) and steps.
"""

import argparse
import json
import sys

import numpy as np
from openpi_client import image_tools, websocket_client_policy

from generate import instruction, make_env, render


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--tasks", required=True)
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--image", type=int, default=64)
    ap.add_argument("--max-steps", type=int, default=200)
    ap.add_argument("--execute", type=int, default=0)
    ap.add_argument("--reconnect", action="store_true", help="one connection per trial (paired noise)")
    args = ap.parse_args()
    import metaworld

    client = websocket_client_policy.WebsocketClientPolicy(host=args.host, port=args.port)
    meta = client.get_server_metadata()
    h, w, _ = meta["image_shape"]
    keys = meta["image_keys"]
    cameras = [k.rsplit("/", 1)[-1] for k in keys]
    stride = int(meta["history_stride"])
    horizon = int(meta["action_horizon"])
    execute = min(args.execute or max(1, horizon // 2), horizon)

    def needed(t):
        # Inference happens every `execute` steps and reads the views of its own step and
        # of `stride` steps earlier; rendering only those (about 1 step in `execute`)
        # changes nothing the policy sees, and rendering is most of an episode's time.
        return t % execute == 0 or (t + stride) % execute == 0
    for task in args.tasks.split(","):
        mt = metaworld.MT1(task, seed=args.seed)
        envs = {c: make_env(mt, task, c, args.image) for c in cameras}
        lead = envs[cameras[0]]
        outcomes, lengths = [], []
        for trial in range(args.trials):
            if args.reconnect and trial > 0:
                # openpi-client 0.1.2 (pinned) has no close(); its connection is `_ws`.
                client._ws.close()
                client = websocket_client_policy.WebsocketClientPolicy(host=args.host, port=args.port)
            variation = mt.train_tasks[trial % len(mt.train_tasks)]
            for env in envs.values():
                env.set_task(variation)
            obs, _ = lead.reset()
            for env in envs.values():
                if env is not lead:
                    env.reset()
            def views_now():
                return {c: image_tools.resize_with_pad(render(envs[c], c), h, w) for c in cameras}

            history = {0: views_now()}  # history[t]: the views at step t, for the steps inference reads
            succeeded, steps = False, 0
            limit = min(args.max_steps, lead.max_path_length)
            while steps < limit and not succeeded:
                views, past = history[steps], history[max(0, steps - stride)]
                request = {meta["state_key"]: obs.astype(np.float32), meta["prompt_key"]: instruction(task)}
                for key, c in zip(keys, cameras):
                    request[key] = views[c]
                    request[key + "_past"] = past[c]
                chunk = client.infer(request)["actions"]
                for action in chunk[:execute]:
                    action = np.clip(action[:4], -1.0, 1.0)
                    obs, _, _, _, info = lead.step(action)
                    for env in envs.values():
                        if env is not lead:
                            env.step(action)
                    steps += 1
                    if info["success"]:
                        succeeded = True
                    if succeeded or steps >= limit:
                        break
                    if needed(steps):
                        history[steps] = views_now()
            outcomes.append(int(succeeded))
            lengths.append(steps)
        print(json.dumps({"task": task, "successes": sum(outcomes), "trials": args.trials, "outcomes": outcomes,
                          "steps": lengths}))
        sys.stdout.flush()


if __name__ == "__main__":
    main()
