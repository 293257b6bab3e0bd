"""Drive `robofl serve` with the unmodified openpi-client and print what came back as JSON.

    python drive.py PORT PROMPT

Observations are built from the server's metadata frame alone (image keys and shape,
state key and width, prompt key), as a robot-side client would.
"""

import json
import sys
import urllib.request

import numpy as np
from openpi_client import websocket_client_policy


def episode(port, prompt, requests=3):
    client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port)
    meta = client.get_server_metadata()
    h, w, c = meta["image_shape"]
    rng = np.random.default_rng(0)
    actions, shapes, dtypes, timing = [], [], [], None
    for _ in range(requests):
        obs = {k: rng.integers(0, 256, (h, w, c), dtype=np.uint8) for k in meta["image_keys"]}
        obs[meta["state_key"]] = rng.normal(size=meta["state_dim"]).astype(np.float32)
        obs[meta["prompt_key"]] = prompt
        reply = client.infer(obs)
        actions.append(reply["actions"].tolist())
        shapes.append(list(reply["actions"].shape))
        dtypes.append(str(reply["actions"].dtype))
        timing = reply["server_timing"]
    return meta, actions, shapes, dtypes, timing


def main():
    port, prompt = int(sys.argv[1]), sys.argv[2]
    meta, first, shapes, dtypes, timing = episode(port, prompt)
    _, second, _, _, _ = episode(port, prompt)
    client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port)
    try:
        client.infer({meta["prompt_key"]: prompt})
        error = None
    except RuntimeError as e:
        error = str(e)
    health = urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=10).read().decode()
    print(
        json.dumps(
            {
                "metadata": meta,
                "first": first,
                "second": second,
                "shapes": shapes,
                "dtypes": dtypes,
                "timing_keys": sorted(timing),
                "error": error,
                "health": health,
            }
        )
    )


if __name__ == "__main__":
    main()
