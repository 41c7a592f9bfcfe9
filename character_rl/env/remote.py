"""The env's engine in a child process (``EnvConfig.backend="subprocess"``, and ``"auto"`` when libsumo is taken).

libsumo allows one simulation per process, so a second env in one process runs its engine — SUMO through libsumo
and the observation, safety and reward kernels, a :class:`~character_rl.env.core.RingTraffic` or its roundabout
twin — in a child process of its own. :class:`RemoteTraffic` stands in for that engine in this process: a step is
one message each way over a socket pair (the proto-actions in; the step's :class:`StepResult`, the agents driving
next and their inputs out, arrays as raw bytes: :mod:`character_rl.env.wire`), so the env's outputs are the very
arrays the engine computed. The child is a fresh
interpreter (``sys.executable`` with this process's ``sys.path``) that imports this package, not the caller's
``__main__``, so a script needs no ``if __name__ == "__main__"`` guard. It ignores SIGINT (this process decides
when to stop) and ends when the env closes, when its :class:`RemoteTraffic` is garbage-collected, when this
interpreter exits, or when the socket closes (this process ended, even killed).

A child that dies is one ``RuntimeError`` naming its pid and how it ended, never a hang: every answer is awaited
in slices of ``POLL_S`` that check the child is alive, up to ``REPLY_TIMEOUT_S``. An error the engine raises
(a bad action, a scenario SUMO refuses) is raised here as the same exception, the child's traceback as its cause,
and the engine goes on serving, as it would in this process.
"""

from __future__ import annotations

import contextlib
import pickle
import signal
import socket
import struct
import subprocess
import sys
import time
import traceback
import weakref
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from character_rl.env import wire
from character_rl.env.backend import libsumo_free
from character_rl.env.config import EnvConfig
from character_rl.env.core import RingTraffic
from character_rl.env.network import make_traffic
from character_rl.env.step_result import StepResult

POLL_S = 0.2  # how often (s) a wait for the child's answer checks that the child is still alive
REPLY_TIMEOUT_S = 600.0  # longest wait (s) for one answer (a start, a reset, a step) before the child counts as stuck
CLOSE_TIMEOUT_S = 10.0  # how long (s) a closing env waits for its child to end before killing it


def make_core(config: EnvConfig, *, gui: bool = False) -> RingTraffic | RemoteTraffic:
    """The engine an env drives for ``config.backend``: in a child process for ``subprocess``, and for ``auto``
    when libsumo is taken in this process (:func:`~character_rl.env.backend.libsumo_free`); else in this process
    (``gui`` always is: sumo-gui over TraCI)."""
    remote = config.backend == "subprocess" or (config.backend == "auto" and not libsumo_free())
    return RemoteTraffic(config) if remote and not gui else make_traffic(config, gui=gui)


class RemoteTracebackError(Exception):
    """The traceback of an error raised in the child process, attached as the cause of the error raised here."""


class RemoteTraffic:
    """A traffic engine running in a child process, with the interface the envs use of one in this process
    (``reset``, ``observations``, ``policy_inputs``, ``step``, ``agent_ids_driving``, ``next_inputs``,
    ``truncated``, ``close``); :meth:`call` and :meth:`get` reach any other method or attribute of the engine."""

    def __init__(self, config: EnvConfig) -> None:
        self.config = config
        here, child = socket.socketpair()
        self._conn = wire.Channel(here)
        self._proc = _start_child(child)
        child.close()
        self._finalizer = weakref.finalize(self, _stop, self._proc, self._conn)
        seconds, micro = divmod(round(POLL_S * 1e6), 1_000_000)  # a struct timeval
        here.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, struct.pack("ll", seconds, micro))
        with contextlib.suppress(OSError):  # a child that died at once is found by the wait below
            self._conn.send(wire.pickled(replace(config, backend="libsumo")))  # libsumo is free there
        self._seq = 0
        self._out, self._in = wire.StepCodec(), wire.StepCodec()  # the step frames sent, and those answered
        self._dead: str | None = None  # why the child can no longer answer
        self.step_count = 0
        self._driving: list[str] = []
        self._next: np.ndarray | None = None  # the inputs of the agents driving after the last step
        try:
            self.agent_ids, self.sensing_range_m, self.n_lanes = self._await(0)  # the engine's greeting
        except BaseException:
            self.close()
            raise

    @property
    def pid(self) -> int | None:
        """The child process's id."""
        return self._proc.pid

    # ---- the engine's interface -------------------------------------------------------------------------
    def reset(self, seed: int, characters: np.ndarray, v_target: np.ndarray) -> None:
        """:meth:`RingTraffic.reset` in the child."""
        self.step_count, self._driving = self._request("reset", seed, characters, v_target)
        self._next = None

    def observations(self) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`RingTraffic.observations`: (physical [n, 14], scaled [n, 14]) of the alive agents."""
        return self.call("observations")

    def policy_inputs(self, obs_scaled: np.ndarray) -> np.ndarray:
        """:meth:`RingTraffic.policy_inputs` [n, 18] (float32), its sensor noise drawn in the child."""
        return self.call("policy_inputs", obs_scaled)

    def step(self, proto: np.ndarray) -> StepResult:
        """:meth:`RingTraffic.step` with proto-actions [n_alive, 2]: one message each way."""
        *fields, self.step_count, driving, self._next = self._request("step", proto)
        if driving is not None:  # None: the same agents drive on
            self._driving = driving
        result = StepResult.__new__(StepResult)  # the engine's result, field by field (as unpickling would)
        for name, value in zip(StepResult.__slots__, fields, strict=True):
            setattr(result, name, value)
        return result

    def agent_ids_driving(self) -> list[str]:
        """The agents whose proto-actions the next :meth:`step` takes, in its rows' order."""
        return list(self._driving)

    def next_inputs(self, result: StepResult) -> np.ndarray:
        """The policy inputs [n, 18] of the agents of :meth:`agent_ids_driving` after the last step (``result``)."""
        if self._next is None:
            raise RuntimeError("next_inputs() before a step")
        return self._next

    @property
    def truncated(self) -> bool:
        return self.step_count >= self.config.episode_steps

    def call(self, method: str, *args: Any) -> Any:
        """``engine.method(*args)`` in the child (arguments and result pickled)."""
        return self._request("call", method, *args)

    def get(self, attribute: str) -> Any:
        """``engine.attribute`` of the child's engine (e.g. ``alive``, ``characters``, ``v_target``)."""
        return self._request("get", attribute)

    def close(self) -> None:
        """End the child (after its engine closed SUMO); safe to call twice."""
        self._finalizer()
        self._dead = self._dead or "the env's engine process was closed with the env; make a new env"

    # ---- messages ---------------------------------------------------------------------------------------
    def _request(self, kind: str, *args: Any) -> Any:
        if self._dead is not None:
            raise RuntimeError(self._dead)
        self._seq += 1
        frame = self._out.encode(self._seq, args) if kind == "step" else wire.pickled((self._seq, kind, args))
        try:
            self._conn.send(frame)
        except OSError:  # BrokenPipeError: the child is gone
            raise self._died() from None
        except BaseException:  # e.g. Ctrl-C: the frame may not have gone, so the next one carries its layout again
            self._out = wire.StepCodec()
            raise
        return self._await(self._seq)

    def _await(self, seq: int) -> Any:
        """The child's answer to message ``seq`` (earlier answers, left by an interrupted wait, are skipped);
        its error raised here, its death or silence as one RuntimeError."""
        deadline = time.monotonic() + REPLY_TIMEOUT_S
        while True:
            try:  # the socket's receive timeout (POLL_S) ends a read that waits longer: no poll before each read
                answer_seq, ok, payload = wire.read(self._conn.recv(), True, self._in)
            except BlockingIOError:  # no answer within POLL_S: is the child alive, and within its time?
                if self._proc.poll() is not None:
                    raise self._died() from None
                if time.monotonic() > deadline:
                    self._dead = (f"the env's engine process (pid {self.pid}) gave no answer within "
                                  f"{REPLY_TIMEOUT_S:g} s and was killed; make a new env")
                    self._finalizer()
                    raise RuntimeError(self._dead) from None
                continue
            except (EOFError, OSError):
                raise self._died() from None
            if answer_seq == seq:
                break
        if ok:
            return payload
        error, remote_traceback = payload
        raise error from RemoteTracebackError(remote_traceback)

    def _died(self) -> RuntimeError:
        """The error for a child that ended without being asked to; later calls raise it again."""
        with contextlib.suppress(subprocess.TimeoutExpired):
            self._proc.wait(timeout=CLOSE_TIMEOUT_S)
        code = self._proc.returncode
        if code is not None and code < 0:
            name = signal.Signals(-code).name if -code in signal.valid_signals() else "unknown"
            how = f"killed by signal {-code} ({name})"
        else:
            how = f"exited with code {code}"
        self._dead = (f"the env's engine process (SUMO and the env's kernels, backend 'subprocess') died: pid "
                      f"{self.pid}, {how}; make a new env")
        self._finalizer()
        return RuntimeError(self._dead)


def _start_child(sock: socket.socket) -> subprocess.Popen[bytes]:
    """A fresh interpreter serving an engine on the socket ``sock`` (:func:`serve`), importing from this process's
    ``sys.path`` (so the same ``character_rl``)."""
    fd = sock.fileno()
    code = f"import sys; sys.path[:] = {sys.path!r}; from character_rl.env.remote import serve; serve({fd})"
    return subprocess.Popen([sys.executable, "-c", code], pass_fds=(fd,), stdin=subprocess.DEVNULL)


def _stop(proc: subprocess.Popen[bytes], conn: wire.Channel) -> None:
    """Ask the child to close its engine and end; kill it if it does not within ``CLOSE_TIMEOUT_S``."""
    with contextlib.suppress(OSError):
        conn.send(wire.pickled(None))
    try:
        proc.wait(timeout=CLOSE_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=CLOSE_TIMEOUT_S)
    conn.close()


def serve(fd: int) -> None:
    """The child's main: read the engine's config from the socket ``fd``, build the engine, greet with (agent ids,
    sensing range m, lane count), then answer every ``(seq, kind, args)`` with ``(seq, True, result)`` or
    ``(seq, False, (error, traceback))`` until None or the socket's end."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    conn = wire.Channel(socket.socket(fileno=fd))
    steps_in, steps_out = wire.StepCodec(), wire.StepCodec()
    try:
        engine = make_traffic(wire.read(conn.recv(), None, steps_in))
        conn.send(wire.pickled((0, True, (list(engine.agent_ids), engine.sensing_range_m, engine.n_lanes))))
    except Exception as exc:
        _send_error(conn, 0, exc)
        return
    try:
        while (message := wire.read(conn.recv(), "step", steps_in)) is not None:
            seq, kind, args = message
            try:
                conn.send(_answer(engine, seq, kind, args, steps_out))
            except Exception as exc:
                _send_error(conn, seq, exc)
    except (EOFError, OSError):  # this process's parent ended
        pass
    finally:
        engine.close()
        conn.close()


def _answer(engine: RingTraffic, seq: int, kind: str, args: Sequence[Any], steps: wire.StepCodec) -> wire.Frame:
    """The frame the child sends back for message ``seq``: a step's result field by field, and after it the step
    count, the agents driving next (None when they are those that drove) and their inputs
    (:meth:`RemoteTraffic.step`; encoded by ``steps``), else the pickled answer."""
    if kind == "step":
        before = engine.agent_ids_driving()
        result = engine.step(args[0])
        fields = [getattr(result, name) for name in StepResult.__slots__]
        driving = engine.agent_ids_driving()
        return steps.encode(seq, [*fields, engine.step_count, None if driving == before else driving,
                                  engine.next_inputs(result)])
    if kind == "reset":
        engine.reset(*args)
        answer: Any = engine.step_count, engine.agent_ids_driving()
    elif kind == "call":
        answer = getattr(engine, args[0])(*args[1:])
    else:  # "get"
        answer = getattr(engine, args[0])
    return wire.pickled((seq, True, answer))


def _send_error(conn: wire.Channel, seq: int, exc: Exception) -> None:
    """Send ``exc`` and its traceback; an error that does not pickle goes as a RuntimeError of its text."""
    text = traceback.format_exc()
    try:
        pickle.dumps(exc)
    except Exception:
        exc = RuntimeError(f"{type(exc).__name__}: {exc}")
    with contextlib.suppress(OSError):
        conn.send(wire.pickled((seq, False, (exc, text))))
