"""Camera-like test videos for the decode benchmark, written by lerobot's own encoder.

    python make_videos.py OUT_DIR [--frames 300]

`av1_<size>.mp4` (lerobot's default: SVT-AV1, yuv420p, g=2, crf=30) and `h264_<size>.mp4`
(`vcodec="h264"`, libx264) at 224×224 and 64×64, 30 fps. Content: a textured scene that
pans and a moving object, so that inter prediction has work to do (a static or noise-only
clip would flatter or punish the decoder).
"""

import argparse
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image

from lerobot.datasets.video_utils import encode_video_frames


def scene(size, t, rng_texture):
    h = w = size
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    pan = int(t * size / 150)
    texture = np.roll(rng_texture[:h, : w + size], -pan, axis=1)[:, :w]
    img = np.stack([90 + 60 * np.sin((x + 2 * t) / 9), 110 + 50 * np.cos(y / 7), 120 + 0 * x], -1)
    img += texture[..., None] * 40
    s = size // 5
    cx = int((w - s) * (0.5 + 0.4 * np.sin(t / 20)))
    cy = int((h - s) * (0.5 + 0.4 * np.cos(t / 27)))
    img[cy : cy + s, cx : cx + s] = [230, 60, 40]
    return np.clip(img, 0, 255).astype(np.uint8)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--frames", type=int, default=300)
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for size in [224, 64]:
        texture = rng.random((size, 2 * size), dtype=np.float32)
        with tempfile.TemporaryDirectory() as tmp:
            for t in range(args.frames):
                Image.fromarray(scene(size, t, texture)).save(Path(tmp) / f"frame-{t:06d}.png")
            for name, vcodec in [("av1", "libsvtav1"), ("h264", "h264")]:
                encode_video_frames(tmp, out / f"{name}_{size}.mp4", 30, vcodec=vcodec, overwrite=True)


if __name__ == "__main__":
    main()
