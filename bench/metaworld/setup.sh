#!/usr/bin/env bash
# Make the benchmark's own venv: metaworld (pins mujoco 3.3.0), openpi-client, pyarrow and
# pandas, every version pinned in requirements.txt. Usage: setup.sh [VENV_DIR]
# Offscreen rendering on CPU needs OSMesa (Debian: apt-get install libosmesa6) or EGL;
# run the scripts with MUJOCO_GL=osmesa (or egl).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
venv="${1:-$here/.venv}"
if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv"
fi
"$venv/bin/pip" install --quiet --disable-pip-version-check -r "$here/requirements.txt"
if ! MUJOCO_GL="${MUJOCO_GL:-osmesa}" "$venv/bin/python" -c "
import metaworld
mt = metaworld.MT1('reach-v3', seed=0)
env = mt.train_classes['reach-v3'](render_mode='rgb_array', width=64, height=64)
env.set_task(mt.train_tasks[0]); env.reset(); env.render()
" >/dev/null 2>&1; then
    echo "setup.sh: metaworld installed but offscreen rendering failed; install libosmesa6 (or EGL) and set MUJOCO_GL" >&2
    exit 1
fi
echo "$venv"
