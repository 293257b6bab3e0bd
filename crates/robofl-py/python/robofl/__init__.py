"""robofl's core for Python: federated expert assembly of world-action models.

The algorithms run in Rust (the same code as the ``robofl`` command); this package lets
another engine carry a federation's rounds. Downloads and uploads are the safetensors
objects of robofl's own wire. Every error is a :class:`RoboflError` whose message is the
one line the command line prints.
"""

from ._core import (
    Client,
    Federation,
    RoboflError,
    Strategy,
    __version__,
    convert_moe,
    describe_download,
    describe_upload,
    federated_methods,
    read_adapter,
    read_base,
    resources,
)

__all__ = [
    "Client",
    "Federation",
    "RoboflError",
    "Strategy",
    "__version__",
    "convert_moe",
    "describe_download",
    "describe_upload",
    "federated_methods",
    "read_adapter",
    "read_base",
    "resources",
]
