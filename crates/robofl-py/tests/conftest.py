import pathlib

import pytest

REPO = pathlib.Path(__file__).resolve().parents[3]
SMOKE = REPO / "configs" / "simulate" / "smoke.toml"
METHOD = "mosaic-fard-pcea"


@pytest.fixture(scope="session")
def server_dir(tmp_path_factory):
    """A run directory claimed for the smoke config, its base pretrained once."""
    import robofl

    run_dir = tmp_path_factory.mktemp("server")
    robofl.Federation(run_dir, config=SMOKE)
    return run_dir


def smoke_with(tmp_path: pathlib.Path, **changes: str) -> pathlib.Path:
    """The smoke config with top-level keys replaced (values as TOML)."""
    lines, top_level = [], True
    for line in SMOKE.read_text().splitlines():
        top_level = top_level and not line.startswith("[")
        key = line.split("=", 1)[0].strip()
        replace = top_level and "=" in line and key in changes
        lines.append(f"{key} = {changes.pop(key)}" if replace else line)
    assert not changes, f"no such keys: {changes}"
    out = tmp_path / "config.toml"
    out.write_text("\n".join(lines) + "\n")
    return out
