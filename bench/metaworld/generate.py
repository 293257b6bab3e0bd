"""Meta-World demonstrations as a LeRobot (codebase v3.0) dataset, for robofl.

    MUJOCO_GL=osmesa python generate.py --out DIR [--tasks all|a-v3,b-v3] [--episodes 20]
        [--seed 0] [--image 64] [--views corner] [--video]

Scripted experts (`metaworld.policies`) act on training variations of `metaworld.MT1(task,
seed)`; each episode is cut at its first success and failed episodes are dropped
(BENCHMARK.md). Per frame: the 39-d observation as `observation.state`, one 64×64 RGB
view per camera as `observation.images.<camera>` (PNG bytes in parquet, rendered in the
fast mode: no shadows, no multisampling, offscreen buffer at image size; `corner*` cameras
flipped 180°) — or, with `--video`, one MP4 per camera holding every episode in order, as
lerobot's default encoder writes it (AV1 by SVT-AV1, yuv420p, g=2, crf=30, preset 12;
each episode located by `videos/<key>/from_timestamp`) — the executed (clipped) 4-d
action, and the task. LeRobot's task string is
the instruction; `DIR/manifest.toml` is the Meta-World MT50 task-silo manifest of
`configs/manifests/metaworld-mt50.toml` rewritten in those strings, ready for
`robofl simulate --dataset DIR --manifest DIR/manifest.toml`.

Written with pyarrow directly (lerobot itself needs numpy >= 2, openpi-client < 2);
`robofl`'s reader is tested against datasets written by the real lerobot package.
"""

import argparse
import io
import json
import re
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

HERE = Path(__file__).resolve().parent
MANIFEST = HERE.parent.parent / "configs" / "manifests" / "metaworld-mt50.toml"


def instruction(task):
    """A plain instruction from the task name (`button-press-topdown-v3` -> `button press topdown`)."""
    return re.sub(r"-v\d+$", "", task).replace("-", " ")


def manifest_tasks():
    """Every task of the MT50 manifest, in manifest order, and the manifest text."""
    text = MANIFEST.read_text()
    return re.findall(r'"([a-z-]+-v3)"', text), text


def png(img):
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def make_env(mt, task, camera, size):
    env = mt.train_classes[task](render_mode="rgb_array", camera_name=camera, width=size, height=size)
    env.model.vis.global_.offwidth = size
    env.model.vis.global_.offheight = size
    env.model.light_castshadow[:] = 0
    env.model.vis.quality.offsamples = 0
    return env


def policy_for(task):
    from metaworld.policies import ENV_POLICY_MAP

    return ENV_POLICY_MAP[task]()


def render(env, camera):
    img = env.render()
    return img[::-1, ::-1].copy() if camera.startswith("corner") else img


def episodes_of(task, count, seed, cameras, size, noise=0.0, max_steps=500):
    import metaworld

    mt = metaworld.MT1(task, seed=seed)
    envs = {c: make_env(mt, task, c, size) for c in cameras}
    policy = policy_for(task)
    rng = np.random.default_rng(seed)
    lead = envs[cameras[0]]
    kept, tried = [], 0
    while len(kept) < count and tried < 3 * count:
        variation = mt.train_tasks[tried % len(mt.train_tasks)]
        tried += 1
        for env in envs.values():
            env.set_task(variation)
        obs, _ = lead.reset()
        for c, env in envs.items():
            if env is not lead:
                env.reset()
        frames = []
        for _ in range(min(max_steps, lead.max_path_length)):
            action = policy.get_action(obs)
            if noise > 0:
                action = action + rng.normal(0.0, noise, size=action.shape)
            action = np.clip(action, -1.0, 1.0).astype(np.float32)
            # Every camera sees the state before the action (one env per camera, stepped alike).
            images = {c: png(render(envs[c], c)) for c in cameras}
            frames.append((obs.astype(np.float32), images, action))
            for env in envs.values():
                if env is not lead:
                    env.step(action)
            obs, _, _, _, info = lead.step(action)
            if info["success"] and noise == 0:
                kept.append(frames)
                break
        else:
            if noise > 0:
                # The weaker corpus keeps every episode, successful or not.
                kept.append(frames)
    return kept, tried


def stats(rows):
    a = np.asarray(rows, dtype=np.float64)
    return {
        "min": a.min(0).tolist(),
        "max": a.max(0).tolist(),
        "mean": a.mean(0).tolist(),
        "std": a.std(0).tolist(),
        "count": [len(a)],
    }


FPS = 80


def write_videos(out, cameras, images, fps):
    """Every camera's frames, all episodes in order, as one AV1 MP4 with lerobot's encoder
    settings (`lerobot.datasets.video_utils.encode_video_frames`)."""
    import av
    from PIL import Image

    for c in cameras:
        path = out / "videos" / f"observation.images.{c}" / "chunk-000" / "file-000.mp4"
        path.parent.mkdir(parents=True, exist_ok=True)
        with av.open(str(path), "w") as container:
            stream = container.add_stream("libsvtav1", fps, options={"g": "2", "crf": "30", "preset": "12"})
            stream.pix_fmt = "yuv420p"
            first = Image.open(io.BytesIO(images[c][0]["bytes"]))
            stream.width, stream.height = first.size
            for cell in images[c]:
                rgb = Image.open(io.BytesIO(cell["bytes"])).convert("RGB")
                for packet in stream.encode(av.VideoFrame.from_image(rgb)):
                    container.mux(packet)
            for packet in stream.encode():
                container.mux(packet)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--tasks", default="all")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--image", type=int, default=64)
    ap.add_argument("--views", default="corner")
    ap.add_argument("--max-steps", type=int, default=500)
    ap.add_argument("--video", action="store_true",
                    help="store the cameras as AV1 video (lerobot's default) instead of PNG in parquet")
    ap.add_argument(
        "--noise",
        type=float,
        default=0.0,
        help="Gaussian noise on the expert's actions: the weaker pretraining corpus (episodes run "
        "to --max-steps and are kept whether or not they succeed)",
    )
    args = ap.parse_args()
    all_tasks, manifest_text = manifest_tasks()
    tasks = all_tasks if args.tasks == "all" else args.tasks.split(",")
    cameras = args.views.split(",")
    out = Path(args.out)
    (out / "meta" / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
    (out / "data" / "chunk-000").mkdir(parents=True, exist_ok=True)
    columns = {k: [] for k in ["state", "action", "timestamp", "frame_index", "episode_index", "index", "task_index"]}
    images = {c: [] for c in cameras}
    episodes = []
    started = time.time()
    for t, task in enumerate(tasks):
        kept, tried = episodes_of(task, args.episodes, args.seed, cameras, args.image, args.noise, args.max_steps)
        for frames in kept:
            e = len(episodes)
            first = len(columns["index"])
            for i, (state, imgs, action) in enumerate(frames):
                columns["state"].append(state)
                columns["action"].append(action)
                columns["timestamp"].append(np.float32(i / FPS))
                columns["frame_index"].append(i)
                columns["episode_index"].append(e)
                columns["index"].append(first + i)
                columns["task_index"].append(t)
                for c in cameras:
                    images[c].append({"bytes": imgs[c], "path": f"frame-{i:06d}.png"})
            episodes.append({"episode_index": e, "tasks": [instruction(task)], "length": len(frames),
                             "from": first, "to": first + len(frames)})
        print(f"{task}: kept {len(kept)} of {tried} episodes ({time.time() - started:.0f}s)", file=sys.stderr)
    image_type = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    if args.video:
        table = {}
        write_videos(out, cameras, images, FPS)
    else:
        table = {f"observation.images.{c}": pa.array(images[c], type=image_type) for c in cameras}
    table["observation.state"] = pa.array(columns["state"], type=pa.list_(pa.float32(), 39))
    table["action"] = pa.array(columns["action"], type=pa.list_(pa.float32(), 4))
    table["timestamp"] = pa.array(columns["timestamp"], type=pa.float32())
    for k in ["frame_index", "episode_index", "index", "task_index"]:
        table[k] = pa.array(columns[k], type=pa.int64())
    pq.write_table(pa.table(table), out / "data" / "chunk-000" / "file-000.parquet", compression="snappy")
    pq.write_table(
        pa.table({
            "episode_index": pa.array([e["episode_index"] for e in episodes], type=pa.int64()),
            "tasks": pa.array([e["tasks"] for e in episodes], type=pa.list_(pa.string())),
            "length": pa.array([e["length"] for e in episodes], type=pa.int64()),
            "data/chunk_index": pa.array([0] * len(episodes), type=pa.int64()),
            "data/file_index": pa.array([0] * len(episodes), type=pa.int64()),
            "dataset_from_index": pa.array([e["from"] for e in episodes], type=pa.int64()),
            "dataset_to_index": pa.array([e["to"] for e in episodes], type=pa.int64()),
            "meta/episodes/chunk_index": pa.array([0] * len(episodes), type=pa.int64()),
            "meta/episodes/file_index": pa.array([0] * len(episodes), type=pa.int64()),
            **({
                f"videos/observation.images.{c}/{k}": pa.array(v, type=t)
                for c in cameras
                for k, v, t in [
                    ("chunk_index", [0] * len(episodes), pa.int64()),
                    ("file_index", [0] * len(episodes), pa.int64()),
                    ("from_timestamp", [e["from"] / FPS for e in episodes], pa.float64()),
                    ("to_timestamp", [e["to"] / FPS for e in episodes], pa.float64()),
                ]
            } if args.video else {}),
        }),
        out / "meta" / "episodes" / "chunk-000" / "file-000.parquet",
    )
    # As lerobot writes it: the task string is the pandas index.
    pd.DataFrame({"task_index": range(len(tasks))}, index=[instruction(t) for t in tasks]).to_parquet(
        out / "meta" / "tasks.parquet"
    )
    video_info = {"video.height": args.image, "video.width": args.image, "video.codec": "av1",
                  "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": FPS,
                  "video.channels": 3, "has_audio": False}
    features = {f"observation.images.{c}": {"dtype": "video" if args.video else "image",
                                            "shape": [args.image, args.image, 3],
                                            "names": ["height", "width", "channel"],
                                            **({"info": video_info} if args.video else {})} for c in cameras}
    features["observation.state"] = {"dtype": "float32", "shape": [39], "names": None}
    features["action"] = {"dtype": "float32", "shape": [4], "names": ["dx", "dy", "dz", "grip"]}
    for k, d in [("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                 ("index", "int64"), ("task_index", "int64")]:
        features[k] = {"dtype": d, "shape": [1], "names": None}
    info = {
        "codebase_version": "v3.0", "robot_type": "sawyer", "total_episodes": len(episodes),
        "total_frames": len(columns["index"]), "total_tasks": len(tasks), "chunks_size": 1000,
        "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "fps": FPS,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4" if args.video else None,
        "features": features,
    }
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    (out / "meta" / "stats.json").write_text(json.dumps(
        {"observation.state": stats(columns["state"]), "action": stats(columns["action"])}, indent=1))
    names = {t: instruction(t) for t in all_tasks}
    rewritten = re.sub(r'"([a-z-]+-v3)"', lambda m: json.dumps(names[m.group(1)]), manifest_text)
    if args.tasks != "all":
        rewritten = "# Only a subset of the tasks was generated: this manifest lists all 50.\n" + rewritten
    (out / "manifest.toml").write_text(rewritten)
    print(json.dumps({"episodes": len(episodes), "frames": len(columns["index"]),
                      "seconds": round(time.time() - started, 1)}))


if __name__ == "__main__":
    main()
