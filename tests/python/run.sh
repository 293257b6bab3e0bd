#!/usr/bin/env bash
# The Python suites: robofl's Python package (crates/robofl-py/tests), the Flower app
# (flower/tests, a real SuperLink and four SuperNodes on 127.0.0.1) and the Meta-World
# runner's statistics (bench/metaworld/tests, no simulator). Part of the README's
# test command, after `cargo test --workspace` (whose build it reuses: the package builds
# with the workspace's dev profile into the same target/).
#
# It makes a throwaway venv under target/python-venv with tests/python/requirements.txt,
# installs the package with pip (maturin) and the app, and runs pytest. Without python3 it
# is skipped with a notice, unless ROBOFL_REQUIRE_PYTHON=1 (as .ci/run sets).
set -euo pipefail
repo="$(cd "$(dirname "$0")/../.." && pwd)"
cd "$repo"
if ! python3 -c "import venv, ensurepip" 2>/dev/null; then
    if [ "${ROBOFL_REQUIRE_PYTHON:-0}" = 1 ]; then
        echo "tests/python/run.sh: python3 with venv is required (ROBOFL_REQUIRE_PYTHON=1)" >&2
        exit 1
    fi
    echo "tests/python/run.sh: no python3 with venv here; the Python suites are skipped"
    exit 0
fi
target="${CARGO_TARGET_DIR:-$repo/target}"
venv="$target/python-venv"
stamp="$venv/.requirements"
if ! cmp -s tests/python/requirements.txt "$stamp" 2>/dev/null; then
    rm -rf "$venv"
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet --disable-pip-version-check -r tests/python/requirements.txt
    cp tests/python/requirements.txt "$stamp"
fi
export FLWR_TELEMETRY_ENABLED=0 FLWR_DISABLE_UPDATE_CHECK=1
# The package is built from the working tree each time (cargo decides what is stale); no
# build isolation: the pinned maturin above is the backend.
export PATH="$venv/bin:$PATH"
"$venv/bin/pip" install --quiet --disable-pip-version-check --no-build-isolation --force-reinstall --no-deps \
    ./crates/robofl-py ./flower
# The Flower test compares against the command line's `robofl simulate`: the binary of the
# workspace's test build (a no-op after `cargo test --workspace`; building robofl-cli alone
# would unify other features and compile the engine again).
cargo test --workspace --no-run --quiet
export ROBOFL_BIN="$target/debug/robofl"
"$venv/bin/python" -m pytest -q -p no:cacheprovider crates/robofl-py/tests flower/tests bench/metaworld/tests "$@"
