"""The frames between an env and its engine in a child process (:mod:`character_rl.env.remote`).

A frame is one message of a :class:`Channel`: its length, then its bytes, over a stream socket. Its first byte says
its kind: ``P``, any picklable object; ``S``, a step's values (the proto-actions in, the step's arrays out) with
every numpy array (also those in a dict of arrays) as its raw bytes. A step's values keep their kinds, dtypes and
shapes from step to step, so a :class:`StepCodec` sends their layout only when it changed and the receiving codec
keeps the last one it read: a step frame then holds its sequence number, the other values (numbers, ids) pickled
together, and the arrays' bytes. Pickling a step's dozen arrays one by one, or their layout every step, costs about
as much again as the rest of the frame, on a path taken every step (docs/vector_envs.md has the figures). Arrays
come out writable, C-ordered, bit for bit.
"""

from __future__ import annotations

import math
import os
import pickle
import socket
import struct
from collections.abc import Sequence
from typing import Any

import numpy as np

PICKLED, STEP = b"P"[0], b"S"[0]
_LENGTH = struct.Struct("<Q")  # a frame's length (bytes), in front of it on the socket
_READ_BYTES = 1 << 16  # bytes asked for per read: a step's frame in one read
_STEP_HEAD = struct.Struct("<qII")  # sequence number, bytes of the layout (0: the last one), bytes of the others

Frame = list[Any]  # a frame as the buffers (bytes, C-ordered arrays) that make it up, one after another
_Layout = tuple[Any, ...]  # per value: (dtype str, shape) of an array, a tuple of (key, dtype str, shape) of a dict
# of arrays, or None for a value pickled with the others
_Plan = list[Any]  # per value: (dtype, shape, offset) of an array, [(key, dtype, shape, offset), ...] of a dict, None


class Channel:
    """Frames over one end of a connected stream socket: each sent in one write of its parts (its length in
    front), most read in one read. A multiprocessing ``Connection`` copies a message twice and spends two reads on
    it; on the path of every step that is a good part of what the child process costs (docs/vector_envs.md)."""

    def __init__(self, sock: socket.socket) -> None:
        self._socket = sock
        self._fd = sock.fileno()
        self._pending = bytearray()  # bytes read past the frames returned so far

    def fileno(self) -> int:
        return self._fd

    def send(self, frame: Frame) -> None:
        """Send one frame, given as its parts (blocking until the socket took all of it)."""
        total = sum(memoryview(part).nbytes for part in frame)
        buffers = [_LENGTH.pack(total), *frame]
        written = os.writev(self._fd, buffers)
        if written < _LENGTH.size + total:  # the socket took a part: the rest in plain writes
            rest = memoryview(b"".join(buffers))[written:]
            while rest:
                rest = rest[os.write(self._fd, rest):]

    def recv(self) -> bytes | memoryview:
        """The next frame's bytes (blocking until it is whole); EOFError when the other end closed."""
        if not self._pending:  # most frames: one read, which holds the whole frame
            chunk = os.read(self._fd, _READ_BYTES)
            if len(chunk) >= _LENGTH.size and len(chunk) == _LENGTH.size + _LENGTH.unpack_from(chunk)[0]:
                return memoryview(chunk)[_LENGTH.size:]
            if not chunk:
                raise EOFError("the other end of the channel closed")
            self._pending += chunk
        while True:
            if len(self._pending) >= _LENGTH.size:
                end = _LENGTH.size + _LENGTH.unpack_from(self._pending)[0]
                if len(self._pending) >= end:
                    frame = bytes(self._pending[_LENGTH.size:end])
                    del self._pending[:end]
                    return frame
            chunk = os.read(self._fd, _READ_BYTES)
            if not chunk:
                raise EOFError("the other end of the channel closed")
            self._pending += chunk

    def close(self) -> None:
        self._socket.close()


def pickled(obj: Any) -> Frame:
    """A ``P`` frame of ``obj``."""
    return [bytes((PICKLED,)), pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)]


class StepCodec:
    """One end of a stream of step frames: :meth:`encode` on the sending side, :meth:`decode` on the receiving
    side, each codec remembering the last layout it sent or read. Every frame one codec encodes must be decoded,
    in order, by one codec (``P`` frames in between do not count)."""

    def __init__(self) -> None:
        self._layout: _Layout | None = None  # the last layout sent (encoding side)
        self._plan: _Plan | None = None  # where the last layout read puts each value (decoding side)

    def encode(self, seq: int, values: Sequence[Any]) -> Frame:
        """An ``S`` frame of message ``seq`` with ``values``: arrays and dicts of arrays as raw bytes, the rest
        pickled together; the layout only when it differs from the last frame's. The arrays themselves are parts
        of the frame (no copy), so they must not change before it is sent."""
        layout: list[Any] = []
        chunks: list[Any] = []
        others: list[Any] = []
        for value in values:
            if _raw(value):
                layout.append((value.dtype.str, value.shape))
                chunks.append(_contiguous(value))
            elif isinstance(value, dict) and value and all(map(_raw, value.values())):
                layout.append(tuple((key, a.dtype.str, a.shape) for key, a in value.items()))
                chunks.extend(_contiguous(a) for a in value.values())
            else:
                layout.append(None)
                others.append(value)
        frozen = tuple(layout)
        head = b"" if frozen == self._layout else pickle.dumps(frozen, protocol=pickle.HIGHEST_PROTOCOL)
        self._layout = frozen
        rest = pickle.dumps(others, protocol=pickle.HIGHEST_PROTOCOL)
        return [bytes((STEP,)), _STEP_HEAD.pack(seq, len(head), len(rest)), head, rest, *chunks]

    def decode(self, frame: bytes | memoryview) -> tuple[int, list[Any]]:
        """The sequence number and the values of an ``S`` frame."""
        seq, head_length, rest_length = _STEP_HEAD.unpack_from(frame, 1)
        view = memoryview(frame)
        start = 1 + _STEP_HEAD.size
        if head_length:
            self._plan = _plan(pickle.loads(view[start:start + head_length]))
        elif self._plan is None:
            raise ValueError("a step frame without its layout, before any frame that had one")
        start += head_length
        others = iter(pickle.loads(view[start:start + rest_length]))
        body = bytearray(view[start + rest_length:])  # one copy, which the arrays share: writable
        values: list[Any] = []
        for entry in self._plan:
            if entry is None:
                values.append(next(others))
            elif isinstance(entry, tuple):
                values.append(np.ndarray(entry[1], entry[0], body, entry[2]))
            else:
                values.append({key: np.ndarray(shape, dtype, body, offset) for key, dtype, shape, offset in entry})
        return seq, values


def read(frame: bytes | memoryview, step_tag: Any, codec: StepCodec) -> Any:
    """What a frame holds: a ``P`` frame's object, an ``S`` frame's ``(seq, step_tag, values)`` (the tag standing
    where a pickled message has its kind or its success flag), decoded by ``codec``."""
    if frame[0] == PICKLED:
        return pickle.loads(memoryview(frame)[1:])
    seq, values = codec.decode(frame)
    return seq, step_tag, values


def _plan(layout: _Layout) -> _Plan:
    """Where each value of ``layout`` lies in a frame's body: the arrays' bytes one after another."""
    offset = 0

    def place(dtype_str: str, shape: tuple[int, ...]) -> tuple[np.dtype[Any], tuple[int, ...], int]:
        nonlocal offset
        dtype = np.dtype(dtype_str)
        at, offset = offset, offset + math.prod(shape) * dtype.itemsize
        return dtype, shape, at

    plan: _Plan = []
    for entry in layout:
        if entry is None or isinstance(entry[0], str):  # a pickled value, or an array's (dtype str, shape)
            plan.append(entry if entry is None else place(*entry))
        else:
            plan.append([(key, *place(dtype_str, shape)) for key, dtype_str, shape in entry])
    return plan


def _raw(value: Any) -> bool:
    """Whether ``value`` goes as raw bytes: a numpy array of plain numbers (not of Python objects)."""
    return isinstance(value, np.ndarray) and not value.dtype.hasobject


def _contiguous(array: np.ndarray) -> Any:
    """``array`` as a buffer of its bytes in C order (itself when it already is one)."""
    return array if array.flags.c_contiguous else array.tobytes()
