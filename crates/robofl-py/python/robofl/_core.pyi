"""Type stubs of ``robofl._core`` (the Rust extension module)."""

import os
import pathlib
from collections.abc import Callable, Mapping
from typing import Any, Literal, final

__all__ = ["Client", "Federation", "RoboflError", "Strategy", "__version__", "convert_moe", "describe_download", "describe_upload", "federated_methods", "read_adapter", "read_base", "resources"]

__version__: str

_StrPath = str | os.PathLike[str]

class RoboflError(Exception):
    """An error of robofl's core: bad input, a refused upload, a failed round."""

def federated_methods() -> list[str]: ...

@final
class Federation:
    """A federation's data, task silos and frozen base, opened from a run config.

    Without ``base`` it opens as the server: ``run_dir`` is claimed for the config and the
    base is pretrained into ``run_dir/base`` unless present. With ``base`` it opens as a
    client: the base must exist there and nothing is written.
    """

    def __new__(
        cls,
        run_dir: _StrPath,
        config: _StrPath | None = None,
        base: _StrPath | None = None,
        min_participants: int | None = None,
    ) -> Federation: ...
    @property
    def clients(self) -> int: ...
    @property
    def client_names(self) -> list[str]: ...
    @property
    def rounds(self) -> int: ...
    @property
    def min_participants(self) -> int: ...
    @property
    def run_dir(self) -> pathlib.Path: ...
    def config_json(self) -> str: ...
    def fingerprint(self) -> str: ...
    def resources(self, method: str) -> dict[str, Any]: ...
    def strategy(self, method: str) -> Strategy: ...
    def client(self, method: str, client: int) -> Client: ...
    def run(
        self,
        method: str,
        exchange: Callable[[dict[int, bytes]], Mapping[int, bytes | str]],
        progress: Callable[[str], object] | None = None,
    ) -> pathlib.Path:
        """``robofl server``'s round loop; ``exchange`` carries each round's downloads
        and returns each client's upload bytes, or a reason it has none. Returns the
        deployment directory."""

@final
class Strategy:
    @property
    def name(self) -> str: ...
    def configure_round(self, round: int, clients: list[int]) -> dict[int, bytes]: ...
    def aggregate(self, round: int, uploads: list[bytes]) -> dict[str, Any]:
        """Report keys: accepted, rejected, server_steps, server_mean_loss, notes."""
    def save_state(self) -> bytes: ...
    def restore_state(self, state: bytes) -> None: ...
    def save_deployment(self, dir: _StrPath) -> list[pathlib.Path]: ...

@final
class Client:
    @property
    def id(self) -> int: ...
    @property
    def name(self) -> str: ...
    @property
    def frames(self) -> int: ...
    def run_round(self, download: bytes) -> bytes: ...
    def answer(self, download: bytes, state_dir: _StrPath) -> bytes:
        """Train the round once, committing learner and upload to ``state_dir``; the
        same round asked again returns the same upload."""
    def save_state(self) -> bytes: ...
    def restore_state(self, state: bytes) -> None: ...

def read_base(path: _StrPath) -> dict[str, Any]: ...
def read_adapter(path: _StrPath, base: _StrPath | None = None) -> dict[str, Any]: ...
def describe_download(download: bytes) -> dict[str, Any]: ...
def describe_upload(upload: bytes) -> dict[str, Any]: ...
def convert_moe(
    moe: _StrPath,
    out: _StrPath,
    rank: int | None = None,
    weights: Literal["pcea", "uniform"] = "pcea",
) -> list[pathlib.Path]: ...
def resources(
    model: str,
    method: str,
    experts: int,
    rank: int | None = None,
    alpha: float | None = None,
    client_experts: int | None = None,
) -> dict[str, Any]: ...
