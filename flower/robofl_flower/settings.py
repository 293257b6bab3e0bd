"""What a SuperNode must be told about its robofl client (``--node-config``)."""

from dataclasses import dataclass
from typing import Mapping

# `--node-config` keys of a SuperNode running robofl's ClientApp.
CLIENT = "robofl-client"
BASE = "robofl-base"
STATE_DIR = "robofl-state-dir"
CONFIG = "robofl-config"

# The Flower registration name that gives a node a slot when SuperNode authentication is on
# (`flwr supernode register KEY.pub CONNECTION --name robofl-client-K`).
NAME_PREFIX = "robofl-client-"

# Message content names.
DOWNLOAD = "download"
UPLOAD = "upload"
ROUND_INFO = "robofl"


@dataclass(frozen=True)
class NodeSettings:
    client: int
    base: str
    state_dir: str
    config: str | None

    @staticmethod
    def of(node_config: Mapping[str, object]) -> "NodeSettings":
        """The settings in a node's config; ValueError naming the key at fault."""

        def required(key: str) -> object:
            if key not in node_config or node_config[key] in ("", None):
                raise ValueError(f"node config '{key}' is missing (flower-supernode --node-config)")
            return node_config[key]

        client = required(CLIENT)
        if isinstance(client, bool) or not isinstance(client, int) or client < 0:
            raise ValueError(f"node config '{CLIENT}' = {client!r} is not a client slot (0, 1, …)")
        base, state_dir = required(BASE), required(STATE_DIR)
        config = node_config.get(CONFIG) or None
        for key, value in ((BASE, base), (STATE_DIR, state_dir), (CONFIG, config)):
            if value is not None and not isinstance(value, str):
                raise ValueError(f"node config '{key}' = {value!r} is not a path")
        return NodeSettings(client, str(base), str(state_dir), config)  # type: ignore[arg-type]


def slot_of_name(name: str) -> int | None:
    """The slot a registration name gives, or None."""
    if not name.startswith(NAME_PREFIX):
        return None
    digits = name[len(NAME_PREFIX):]
    return int(digits) if digits.isascii() and digits.isdigit() else None
