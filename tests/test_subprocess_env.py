"""Envs whose engine runs in a child process (backend "subprocess", and "auto" when libsumo is taken): several envs
in one process, the peer suites, vector envs, outputs equal to in-process libsumo, close and crash of the child."""

from __future__ import annotations

import functools
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import pytest
from pettingzoo.test import parallel_seed_test

from character_rl.env import EnvConfig, RoundaboutEnv, RoundaboutParallelEnv, make_vec, wire
from character_rl.env.backend import libsumo_free
from character_rl.env.core import RingTraffic
from character_rl.env.network import NetworkTraffic
from character_rl.env.remote import RemoteTracebackError, RemoteTraffic
from character_rl.scenario.population import BackgroundGroup
from tests.helpers import load_script

Step = tuple[dict[str, Any], ...]


@pytest.fixture
def made() -> Iterator[list[Any]]:
    """Envs to close after the test, whatever happened (a test that fails must not leave libsumo taken)."""
    envs: list[Any] = []
    yield envs
    for env in envs:
        env.close()


def _maker(made: list[Any], make: Callable[[], Any]) -> Callable[[], Any]:
    """``make``, remembering every env it makes in ``made``."""
    def wrapped() -> Any:
        made.append(make())
        return made[-1]
    return wrapped


def _random_actions(env: RoundaboutParallelEnv, rng: np.random.Generator, accel_low: float = -1.0
                    ) -> dict[str, np.ndarray]:
    """Uniform proto-actions, the acceleration's from ``accel_low`` up."""
    return {a: rng.uniform((accel_low, -1.0), 1.0) for a in env.agents}


def _plain(step: Step) -> Step:
    """A step's dicts with every info as a plain dict (the envs build them on first use)."""
    *head, infos = step
    return (*head, {a: dict(i) for a, i in infos.items()})


def _assert_same(a: Any, b: Any) -> None:
    """Equal values, arrays exactly (bit for bit), through nested dicts and lists."""
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _assert_same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _assert_same(x, y)
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    else:
        assert a == b


def _drive_side_by_side(envs: list[RoundaboutParallelEnv], steps: int, seed: int,
                        options: dict[str, Any] | None = None, accel_low: float = -1.0) -> int:
    """Reset every env with ``seed`` and step them all with the same random actions (:func:`_random_actions`),
    checking that each gives the first one's outputs bit for bit, infos included; the number of steps made."""
    first = [env.reset(seed=seed, options=options) for env in envs]
    for other in first[1:]:
        _assert_same(first[0], other)
    rng = np.random.default_rng(seed)
    for n in range(steps):
        if not envs[0].agents:
            return n
        actions = _random_actions(envs[0], rng, accel_low)
        out = [_plain(env.step(actions)) for env in envs]
        for other in out[1:]:
            _assert_same(out[0], other)
    return steps


def test_two_envs_in_one_process_step_side_by_side(made: list[Any]) -> None:
    assert libsumo_free()
    first = _maker(made, lambda: RoundaboutParallelEnv(episode_steps=100))()
    second = _maker(made, lambda: RoundaboutParallelEnv(episode_steps=100))()
    assert (first.backend, second.backend) == ("libsumo", "subprocess")  # "auto": libsumo here was taken
    assert _drive_side_by_side([first, second], 60, seed=3) == 60


def test_subprocess_gives_the_outputs_of_libsumo_in_this_process(made: list[Any]) -> None:
    # sensor noise (drawn in the engine), SUMO-driven background cars and lane changes: all must match bit for bit
    config = EnvConfig(n_agents=8, background=(BackgroundGroup(6),), observation_noise_std=0.05, episode_steps=200)
    here = _maker(made, lambda: RoundaboutParallelEnv(config, backend="libsumo"))()
    child = _maker(made, lambda: RoundaboutParallelEnv(config, backend="subprocess"))()
    assert isinstance(here.core, RingTraffic) and isinstance(child.core, RemoteTraffic)
    options = {"characters": {"agent_0": [1.5, 0.2, 0.1]}}
    assert _drive_side_by_side([here, child], 50, seed=11, options=options) == 50


def test_the_roundabout_runs_through_the_subprocess_backend(made: list[Any], roundabout: Path) -> None:
    config = EnvConfig(scenario=str(roundabout), n_agents=4, sensing_range_m=50.0, episode_steps=700)
    here = _maker(made, lambda: RoundaboutParallelEnv(config, backend="libsumo"))()
    child = _maker(made, lambda: RoundaboutParallelEnv(config, backend="subprocess"))()
    assert _drive_side_by_side([here, child], 700, seed=2, accel_low=0.0) == 700
    assert isinstance(here.core, NetworkTraffic) and isinstance(child.core, RemoteTraffic)
    assert child.core.get("trips_ended") == here.core.trips_ended > 0  # trips ended and began again, alike


def test_pettingzoo_seed_suite_passes_with_its_default_arguments(made: list[Any]) -> None:
    parallel_seed_test(_maker(made, lambda: RoundaboutParallelEnv(episode_steps=300)))
    assert [env.backend for env in made] == ["libsumo", "subprocess"]


@pytest.mark.slow
def test_pettingzoo_seed_suite_passes_on_the_default_env(made: list[Any]) -> None:
    parallel_seed_test(_maker(made, RoundaboutParallelEnv))  # a whole 3000-step episode of 21 agents, twice


def test_pettingzoo_seed_suite_passes_on_the_roundabout(made: list[Any], roundabout: Path) -> None:
    config = EnvConfig(scenario=str(roundabout), n_agents=3, sensing_range_m=50.0, episode_steps=200)
    parallel_seed_test(_maker(made, lambda: RoundaboutParallelEnv(config)))


def test_gymnasium_sync_vector_env_of_two_envs(made: list[Any]) -> None:
    vec = gymnasium.vector.SyncVectorEnv([lambda: RoundaboutEnv(episode_steps=40) for _ in range(2)])
    made.append(vec)
    assert [env.unwrapped.parallel.backend for env in vec.envs] == ["libsumo", "subprocess"]
    obs, _ = vec.reset(seed=[5, 5])
    assert obs.shape == (2, 18) and np.array_equal(obs[0], obs[1])
    rng = np.random.default_rng(0)
    ended = 0
    for _ in range(45):  # across the end of the first episodes: the vector env resets them
        action = np.repeat(rng.uniform(-1.0, 1.0, (1, 2)), 2, axis=0).astype(np.float32)
        obs, reward, _, truncated, _ = vec.step(action)
        assert np.array_equal(obs[0], obs[1]) and reward[0] == reward[1]
        ended += int(truncated.sum())
    assert ended == 2


def test_an_evaluation_env_beside_a_training_env(made: list[Any]) -> None:
    def train_rewards(env: RoundaboutParallelEnv, steps: int, rng: np.random.Generator) -> list[float]:
        return [sum(env.step(_random_actions(env, rng))[1].values()) for _ in range(steps)]

    def evaluate(env: RoundaboutEnv) -> list[float]:
        env.reset(seed=7, options={"character": [1.0, 1.0, 1.0]})
        return [float(env.step(np.array([0.5, 0.0]))[1]) for _ in range(30)]

    train = _maker(made, lambda: RoundaboutParallelEnv(n_agents=6, episode_steps=200))()
    evaluation = _maker(made, lambda: RoundaboutEnv(episode_steps=30))()
    assert (train.backend, evaluation.parallel.backend) == ("libsumo", "subprocess")
    train.reset(seed=1)
    rng = np.random.default_rng(1)
    rewards = train_rewards(train, 20, rng)
    first = evaluate(evaluation)
    rewards += train_rewards(train, 20, rng)
    assert evaluate(evaluation) == first  # the same evaluation episode each time
    for env in made:
        env.close()
    made.clear()
    alone = _maker(made, lambda: RoundaboutParallelEnv(n_agents=6, episode_steps=200))()
    assert alone.backend == "libsumo"  # the closed envs gave libsumo back
    alone.reset(seed=1)
    assert train_rewards(alone, 40, np.random.default_rng(1)) == rewards  # evaluating changed nothing in training


def test_make_vec_gives_n_envs_in_child_processes(made: list[Any]) -> None:
    vec = make_vec(3, episode_steps=20, n_agents=3)
    made.append(vec)
    assert vec.num_envs == 3 and vec.single_observation_space.shape == (18,)
    assert all(env.unwrapped.parallel.backend == "subprocess" for env in vec.envs)
    assert libsumo_free()  # this process's libsumo stays free
    obs, _ = vec.reset()
    assert not np.array_equal(obs[0], obs[1])  # env i has seed config.seed + i: other episodes
    for _ in range(25):
        obs, reward, _, _, _ = vec.step(vec.action_space.sample())
    assert obs.shape == (3, 18) and reward.shape == (3,)
    with pytest.raises(ValueError, match=r"n: must be an integer >= 1 \(the number of envs\), got 0"):
        make_vec(0)


def test_sb3_td3_learns_through_make_vec(made: list[Any]) -> None:
    torch = pytest.importorskip("torch")
    sb3 = pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.vec_env import DummyVecEnv

    vec = make_vec(2, episode_steps=25, n_agents=3)
    made.append(vec)
    sb3_vec = DummyVecEnv([functools.partial(lambda env: env, env) for env in vec.envs])  # SB3's own vector API
    model = sb3.TD3("MlpPolicy", sb3_vec, learning_starts=20, batch_size=16, policy_kwargs={"net_arch": [16, 16]},
                    seed=0, device="cpu")
    before = [p.detach().clone() for p in model.actor.parameters()]
    model.learn(total_timesteps=60)
    assert model.num_timesteps >= 60
    assert any(not torch.equal(b, p) for b, p in zip(before, model.actor.parameters(), strict=True))
    action, _ = model.predict(sb3_vec.reset(), deterministic=True)
    assert action.shape == (2, 2)


def test_a_killed_child_is_one_clear_error_not_a_hang(made: list[Any]) -> None:
    env = _maker(made, lambda: RoundaboutParallelEnv(n_agents=3, backend="subprocess"))()
    env.reset(seed=0)
    pid = env.core.pid
    assert pid is not None
    os.kill(pid, signal.SIGKILL)
    start = time.monotonic()
    message = r"engine process .* died: pid \d+, killed by signal 9 \(SIGKILL\); make a new env"
    with pytest.raises(RuntimeError, match=message):
        env.step({a: np.zeros(2) for a in env.agents})
    with pytest.raises(RuntimeError, match=message):  # and again, at once
        env.reset(seed=1)
    assert time.monotonic() - start < 10.0
    env.close()


def test_close_ends_the_child_and_so_does_dropping_the_env() -> None:
    env = RoundaboutParallelEnv(n_agents=2, backend="subprocess")
    proc = env.core._proc  # type: ignore[union-attr]
    env.reset(seed=0)
    env.close()
    assert proc.poll() == 0  # it closed its SUMO and ended
    env.close()  # twice is fine
    with pytest.raises(RuntimeError, match="closed with the env; make a new env"):
        env.reset(seed=0)
    dropped = RoundaboutParallelEnv(n_agents=2, backend="subprocess")
    proc = dropped.core._proc  # type: ignore[union-attr]
    del dropped
    assert proc.wait(timeout=10) == 0


def _running(pid: int) -> bool:
    """Whether process ``pid`` exists and has not ended (a zombie has)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_the_child_does_not_outlive_a_killed_parent(tmp_path: Path) -> None:
    script = tmp_path / "parent.py"
    script.write_text("import sys, time\n"  # no __main__ guard: the child does not import this script
                      "from character_rl.env import RoundaboutParallelEnv\n"
                      "env = RoundaboutParallelEnv(n_agents=2, backend='subprocess')\n"
                      "env.reset(seed=0)\n"
                      "print(env.core.pid, flush=True)\n"
                      "time.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                              env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert parent.stdout is not None
    child = int(parent.stdout.readline())
    assert _running(child)
    parent.kill()
    parent.wait()
    deadline = time.monotonic() + 15.0
    while _running(child) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _running(child)


def test_engine_errors_are_raised_here_and_the_env_goes_on(made: list[Any], tmp_path: Path) -> None:
    env = _maker(made, lambda: RoundaboutParallelEnv(n_agents=3, backend="subprocess"))()
    env.reset(seed=0)
    bad = {a: np.zeros(2) for a in env.agents} | {"agent_1": np.array([np.nan, 0.0])}
    with pytest.raises(ValueError, match=r"action: NaN or inf in the action of \['agent_1'\]") as caught:
        env.step(bad)
    assert isinstance(caught.value.__cause__, RemoteTracebackError)  # the child's traceback, to read
    env.step({a: np.zeros(2) for a in env.agents})  # the engine is still there
    assert env.core.get("step_count") == 1
    with pytest.raises(ValueError, match="scenario"):
        RoundaboutParallelEnv(scenario=str(tmp_path), backend="subprocess")  # a folder with no scenario


def test_an_interrupted_wait_does_not_mix_up_the_answers(made: list[Any]) -> None:
    env = _maker(made, lambda: RoundaboutParallelEnv(n_agents=3, backend="subprocess"))()
    env.reset(seed=0)
    core = env.core
    assert isinstance(core, RemoteTraffic)
    channel = core._conn
    recv = channel.recv

    def ctrl_c() -> bytes:  # Ctrl-C while waiting for the answer, before reading it
        channel.recv = recv  # type: ignore[method-assign]
        raise KeyboardInterrupt

    channel.recv = ctrl_c  # type: ignore[method-assign]
    with pytest.raises(KeyboardInterrupt):
        core.get("step_count")
    assert core.get("characters").shape == (3, 3)  # the answer to this call, not the interrupted one's


def test_backend_choices_and_their_errors() -> None:
    assert EnvConfig().backend == "auto"
    with pytest.raises(ValueError, match=r"backend: must be one of 'auto', 'libsumo', 'traci', 'subprocess', got 'x'"):
        EnvConfig(backend="x")
    with pytest.raises(ValueError, match=r"backend: 'subprocess' runs the engine in a child process"):
        RingTraffic(EnvConfig(n_agents=2, backend="subprocess"))
    assert libsumo_free()
    first = RoundaboutParallelEnv(n_agents=2)
    assert not libsumo_free()  # held from construction, before its SUMO starts at the first reset
    first.close()
    assert libsumo_free()


def test_a_step_frame_carries_arrays_bit_for_bit_and_writable() -> None:
    values = [np.arange(6, dtype=np.float32).reshape(2, 3), np.zeros((0, 18), np.float32), np.array([True, False]),
              {"trip": np.array([1, 2], np.int64), "ended": np.array([False, True])}, None, 7, ["agent_0"],
              np.array(["a", None], dtype=object), np.arange(6.0).reshape(2, 3)[:, ::2]]
    sending, receiving = wire.StepCodec(), wire.StepCodec()
    first = b"".join(sending.encode(5, values))
    seq, tag, out = wire.read(first, "step", receiving)
    assert (seq, tag) == (5, "step")
    _assert_same(values, out)
    out[0][0, 0] = 9.0  # a writable array of its own
    assert values[0][0, 0] == 0.0
    assert wire.read(b"".join(wire.pickled(("x", 1))), "step", receiving) == ("x", 1)  # a pickled frame between steps
    values[5], values[6] = 8, ["agent_1"]  # the same layout: the next frame goes without it
    again = b"".join(sending.encode(6, values))
    assert len(again) < len(first) and wire.read(again, "step", receiving)[0] == 6
    _assert_same(values, wire.read(again, "step", receiving)[2])
    values[0] = np.ones((3, 3), np.float64)  # a new shape and dtype: the layout goes again
    _assert_same(values, wire.read(b"".join(sending.encode(7, values)), "step", receiving)[2])
    with pytest.raises(ValueError, match="a step frame without its layout"):
        wire.StepCodec().decode(again)


def test_the_step_benchmark_measures_the_subprocess_backend(monkeypatch: pytest.MonkeyPatch,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    module = load_script(Path(__file__).parents[1] / "benchmarks" / "env_step.py")
    monkeypatch.setattr("sys.argv", ["env_step.py", "--backend", "subprocess", "--steps", "20", "--repeats", "1"])
    module.main()
    out = capsys.readouterr().out.splitlines()
    assert "the two gave the same observations at every step: yes" in out
    assert float(next(line for line in out if line.startswith("ratio subprocess / in-process")).split()[-1]) > 0
    head, verdict = out[-1].rsplit(": ", 1)
    assert head == "goal: subprocess / in-process <= 1.5 (median wall-time ratio)" and verdict in ("met", "NOT met")
