"""The scalars of TensorBoard event files, read with tensorboardX's protobufs (no TensorBoard needed)."""

from __future__ import annotations

import struct
from pathlib import Path


def read_scalars(folder: str | Path) -> list[tuple[int, str, float]]:
    """``(step, tag, value)`` of every scalar in the event files of ``folder``, sorted."""
    from tensorboardX.proto import event_pb2

    scalars = []
    for path in Path(folder).iterdir():
        data = path.read_bytes()
        while data:  # TFRecord framing: length, its CRC, the payload, its CRC
            (length,) = struct.unpack("<Q", data[:8])
            event = event_pb2.Event.FromString(data[12 : 12 + length])
            scalars += [(event.step, value.tag, value.simple_value) for value in event.summary.value]
            data = data[16 + length :]
    return sorted(scalars)
