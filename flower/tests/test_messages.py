"""What a node or the server does with a malformed message or node config: a ValueError
naming the record or key, never a crash deeper in."""

import pytest
from flwr.app import Array, ArrayRecord, RecordDict

from robofl_flower.objects import pack, unpack
from robofl_flower.settings import NodeSettings, slot_of_name


def test_objects_round_trip_and_foreign_arrays_are_refused():
    data = bytes(range(256)) * 5
    assert unpack(pack("download", data), "download") == data
    assert unpack(pack("download", b""), "download") == b""
    with pytest.raises(ValueError, match="no 'upload' object"):
        unpack(pack("download", data), "upload")
    with pytest.raises(ValueError, match="no 'download' object"):
        unpack(RecordDict(), "download")
    floats = Array(dtype="float32", shape=(2,), stype="numpy.ndarray", data=b"\x00" * 8)
    with pytest.raises(ValueError, match="float32 numpy.ndarray array of shape \\(2,\\)"):
        unpack(RecordDict({"download": ArrayRecord(array_dict={"object": floats})}), "download")
    matrix = Array(dtype="uint8", shape=(2, 2), stype="safetensors", data=b"\x00" * 4)
    with pytest.raises(ValueError, match="not one uint8 safetensors object"):
        unpack(RecordDict({"download": ArrayRecord(array_dict={"object": matrix})}), "download")


def test_node_config_is_checked_key_by_key():
    good = {"robofl-client": 2, "robofl-base": "/b", "robofl-state-dir": "/s"}
    assert NodeSettings.of(good) == NodeSettings(2, "/b", "/s", None)
    assert NodeSettings.of({**good, "robofl-config": "/c.toml"}).config == "/c.toml"
    for key in good:
        with pytest.raises(ValueError, match=f"'{key}' is missing"):
            NodeSettings.of({k: v for k, v in good.items() if k != key})
    for bad in (-1, "2", 2.0, True):
        with pytest.raises(ValueError, match="is not a client slot"):
            NodeSettings.of({**good, "robofl-client": bad})
    with pytest.raises(ValueError, match="'robofl-base' = 7 is not a path"):
        NodeSettings.of({**good, "robofl-base": 7})


def test_registration_names_give_slots_only_in_their_own_form():
    assert slot_of_name("robofl-client-0") == 0
    assert slot_of_name("robofl-client-12") == 12
    for name in ("robofl-client-", "robofl-client--1", "robofl-client-1a", "client-1", "", "robofl-client-١"):
        assert slot_of_name(name) is None, name
