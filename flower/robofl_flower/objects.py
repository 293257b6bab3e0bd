"""robofl's wire objects (one safetensors object per download or upload) inside Flower
messages: a single raw ``uint8`` array, which Flower carries in 5 MiB chunks."""

from flwr.app import Array, ArrayRecord, RecordDict

OBJECT = "object"
STYPE = "safetensors"


def pack(name: str, data: bytes) -> RecordDict:
    """A message content holding ``data`` under ``name``."""
    array = Array(dtype="uint8", shape=(len(data),), stype=STYPE, data=data)
    return RecordDict({name: ArrayRecord(array_dict={OBJECT: array})})


def unpack(content: RecordDict, name: str) -> bytes:
    """The object ``pack(name, …)`` put in ``content``; ValueError if it is not there."""
    record = content.array_records.get(name)
    if record is None or OBJECT not in record:
        raise ValueError(f"the message carries no '{name}' object")
    array = record[OBJECT]
    if array.dtype != "uint8" or array.stype != STYPE or len(array.shape) != 1:
        raise ValueError(
            f"the '{name}' object is a {array.dtype} {array.stype} array of shape "
            f"{tuple(array.shape)}, not one uint8 safetensors object"
        )
    return bytes(array.data)
