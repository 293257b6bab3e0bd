#!/usr/bin/env bash
# Decode throughput, robofl against lerobot's own decoders, on the same videos written by
# lerobot's encoder. Usage: bench/video/run.sh [VENV]  (VENV: a venv with lerobot 0.4.4;
# made in a temporary folder when absent). torchcodec needs FFmpeg's shared libraries
# (Debian: apt-get install ffmpeg), which robofl's H.264 path needs too.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
venv="${1:-}"
if [ -z "$venv" ]; then
    venv="$work/venv"
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet "lerobot==0.4.4"
fi
"$venv/bin/python" "$here/make_videos.py" "$work/videos" >/dev/null 2>&1
echo "# robofl (cargo bench -p robofl-lerobot --bench video_decode)"
ROBOFL_VIDEO_BENCH_DIR="$work/videos" cargo bench --quiet -p robofl-lerobot --bench video_decode
echo "# lerobot 0.4.4 (decode_video_frames)"
"$venv/bin/python" "$here/lerobot_decode.py" "$work/videos" 2>/dev/null
