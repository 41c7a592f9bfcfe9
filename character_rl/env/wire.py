"""The frames between an env and its engine in a child process (:mod:`character_rl.env.remote`).

A frame is one message of a :class:`multiprocessing.connection.Connection` (``send_bytes`` / ``recv_bytes``). Its
first byte says its kind: ``P``, any picklable object; ``S``, a step's values (the proto-actions in, the step's
arrays out) with every numpy array (also those in a dict of arrays) as its raw bytes behind a small pickled layout.
Pickling a step's dozen arrays one by one costs about as much again as the layout and one copy of their bytes, on
a path taken every step (docs/vector_envs.md has the figures). Arrays come out writable, C-ordered, bit for bit.
"""

from __future__ import annotations

import math
import pickle
import struct
from collections.abc import Sequence
from typing import Any

import numpy as np

PICKLED, STEP = b"P"[0], b"S"[0]
_STEP_HEAD = struct.Struct("<qI")  # a step frame's sequence number and the length of its pickled layout (bytes)
_ARRAY, _DICT, _VALUE = 0, 1, 2  # a layout entry: an array, a dict of arrays, any other value (pickled in the layout)


def pickled(obj: Any) -> bytes:
    """A ``P`` frame of ``obj``."""
    return bytes((PICKLED,)) + pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)


def step_frame(seq: int, values: Sequence[Any]) -> bytes:
    """An ``S`` frame of message ``seq`` with ``values``: arrays and dicts of arrays as raw bytes, the rest pickled."""
    layout: list[tuple[Any, ...]] = []
    chunks: list[bytes] = []
    for value in values:
        if _raw(value):
            layout.append((_ARRAY, value.dtype.str, value.shape))
            chunks.append(value.tobytes())
        elif isinstance(value, dict) and value and all(map(_raw, value.values())):
            layout.append((_DICT, [(key, a.dtype.str, a.shape) for key, a in value.items()]))
            chunks.extend(a.tobytes() for a in value.values())
        else:
            layout.append((_VALUE, value))
    head = pickle.dumps(layout, protocol=pickle.HIGHEST_PROTOCOL)
    return b"".join((bytes((STEP,)), _STEP_HEAD.pack(seq, len(head)), head, *chunks))


def read(frame: bytes, step_tag: Any) -> Any:
    """What a frame holds: a ``P`` frame's object, an ``S`` frame's ``(seq, step_tag, values)`` (the tag standing
    where a pickled message has its kind or its success flag)."""
    if frame[0] == PICKLED:
        return pickle.loads(memoryview(frame)[1:])
    seq, head_length = _STEP_HEAD.unpack_from(frame, 1)
    start = 1 + _STEP_HEAD.size
    layout = pickle.loads(memoryview(frame)[start:start + head_length])
    body = bytearray(memoryview(frame)[start + head_length:])  # one copy, which the arrays share: writable
    offset = 0

    def array(dtype_str: str, shape: tuple[int, ...]) -> np.ndarray:
        nonlocal offset
        dtype, count = np.dtype(dtype_str), math.prod(shape)
        if count == 0:
            return np.empty(shape, dtype)
        out = np.frombuffer(body, dtype, count, offset).reshape(shape)
        offset += count * dtype.itemsize
        return out

    values: list[Any] = []
    for entry in layout:
        if entry[0] == _ARRAY:
            values.append(array(entry[1], entry[2]))
        elif entry[0] == _DICT:
            values.append({key: array(dtype_str, shape) for key, dtype_str, shape in entry[1]})
        else:
            values.append(entry[1])
    return seq, step_tag, values


def _raw(value: Any) -> bool:
    """Whether ``value`` goes as raw bytes: a numpy array of plain numbers (not of Python objects)."""
    return isinstance(value, np.ndarray) and not value.dtype.hasobject
