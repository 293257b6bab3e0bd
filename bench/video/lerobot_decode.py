"""lerobot's decoders on the benchmark videos, timed as robofl's benchmark times its own:
every frame in order (all timestamps in one call), and single frames at 20 random
timestamps, one `decode_video_frames` call each (what one `LeRobotDataset.__getitem__`
does per camera). Medians of 3. One JSON line per file and backend.

    python lerobot_decode.py DIR
"""

import json
import sys
import time
from pathlib import Path

import av
import torch

from lerobot.datasets.video_utils import decode_video_frames


def median(runs, f):
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return sorted(times)[runs // 2]


def main():
    torch.set_num_threads(2)
    for path in sorted(Path(sys.argv[1]).glob("*.mp4")):
        with av.open(str(path)) as c:
            s = c.streams.video[0]
            stamps = [float(f.pts * f.time_base) for f in c.decode(s)]
            size = f"{s.height}x{s.width}"
        g = torch.Generator().manual_seed(0)
        picks = [stamps[i] for i in torch.randint(0, len(stamps), (20,), generator=g).tolist()]
        for backend in ["torchcodec", "pyav"]:
            try:
                decode_video_frames(path, stamps[:1], 1e-4, backend)
            except Exception as e:  # torchcodec needs FFmpeg's shared libraries
                print(json.dumps({"file": path.stem, "backend": backend, "error": str(e)[:200]}))
                continue
            sequential = median(3, lambda: decode_video_frames(path, stamps, 1e-4, backend))
            random_access = median(3, lambda: [decode_video_frames(path, [t], 1e-4, backend) for t in picks])
            print(json.dumps({"file": path.stem, "backend": backend, "size": size, "frames": len(stamps),
                              "sequential_fps": round(len(stamps) / sequential),
                              "random_access_fps": round(len(picks) / random_access)}))


if __name__ == "__main__":
    main()
