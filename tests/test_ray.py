"""``--backend ray``: training with Ray actors as rollout workers, and the sweeps' and inference's cells as Ray tasks,
on a local Ray instance of 2 CPUs that this module starts once and stops after its tests."""

from __future__ import annotations

import logging
import os
import re
import signal
import sys
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from types import ModuleType

import pandas as pd
import pytest
import torch

from character_rl.analysis.accuracy import AccuracyConfig, estimate_noise_levels, record_episodes
from character_rl.analysis.behaviour import BehaviourConfig, run_jobs, sweep_jobs
from character_rl.cli import main
from character_rl.cluster import check_reachable
from character_rl.env.config import EnvConfig
from character_rl.inference.estimator import EstimatorConfig
from character_rl.joblog import JobLog
from character_rl.rl.collect import Exploration, Transitions
from character_rl.rl.policy import RUN_CHECKPOINT, Policy, torch_threads
from character_rl.rl.ray_workers import RayWorker
from character_rl.rl.train import TrainConfig, Trainer, run_train
from character_rl.trajectories.rollout import RolloutSpec, record_rollouts
from character_rl.trajectories.schema import write_trajectories
from tests.helpers import flat, small_policy

ray = pytest.importorskip("ray")
pytestmark = pytest.mark.filterwarnings("ignore:character inference. the curvature")  # tiny fits are flat

TINY_TOML = ("total_env_steps = 160\nlearning_starts = 64\nrandom_env_steps = 10\nbuffer_capacity = 5000\n"
             "checkpoint_every = 40\nworker_chunk_steps = 20\nseed = 3\n[env]\nn_agents = 6\nepisode_steps = 40\n"
             "[td3]\nbatch_size = 32\nhidden = [16, 16]\nrelabel_fraction = 0.5\ndecomposed_critic = true\n")
"""4 rounds of 2 workers x 20 env steps, each worker's episodes 40 steps long; updates from the first round on."""
FAST = ["--iterations", "5", "--restarts", "1", "--start-grid", "0", "--no-smooth"]


@pytest.fixture(scope="module", autouse=True)
def local_ray() -> Iterator[ModuleType]:
    """One local Ray instance of 2 CPUs for every test here (the commands use it and leave it running)."""
    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.WARNING)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def tiny_toml(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("config") / "tiny.toml"
    path.write_text(TINY_TOML)
    return path


@pytest.fixture(scope="module")
def process_weights(tiny_toml: Path, tmp_path_factory: pytest.TempPathFactory) -> torch.Tensor:
    """The final actor of the tiny run with ``--workers 2`` (worker processes)."""
    run = tmp_path_factory.mktemp("process") / "run"
    assert main(["train", "--config", str(tiny_toml), "--out", str(run), "--workers", "2"]) == 0
    return flat(Policy.load(run / "policy.pt").actor)


def test_a_run_through_ray_ends_with_the_weights_of_the_run_with_two_worker_processes(
        tiny_toml: Path, process_weights: torch.Tensor, tmp_path: Path) -> None:
    run = tmp_path / "run"
    assert main(["train", "--config", str(tiny_toml), "--out", str(run), "--backend", "ray"]) == 0  # 2 by default
    assert torch.equal(flat(Policy.load(run / "policy.pt").actor), process_weights)
    assert [int(float(r)) for r in pd.read_csv(run / "metrics.csv")["episode"]] == [0, 0, 1, 1]  # 2 workers


def test_ctrl_c_and_resume_through_ray_end_with_the_same_weights(tiny_toml: Path, process_weights: torch.Tensor,
                                                                 tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """A SIGINT in round 2 stops the run after it, both workers between episodes; ``--resume`` through Ray plays
    rounds 3 and 4."""
    collect, sent = Trainer._collect, []

    def collect_and_interrupt(self: Trainer) -> Transitions:
        if self.env_step == 40 and not sent:
            sent.append(self.env_step)
            os.kill(os.getpid(), signal.SIGINT)
        return collect(self)

    monkeypatch.setattr(Trainer, "_collect", collect_and_interrupt)
    run = tmp_path / "run"
    assert main(["train", "--config", str(tiny_toml), "--out", str(run), "--backend", "ray"]) == 130
    ckpt = torch.load(run / RUN_CHECKPOINT, weights_only=False)
    assert sent == [40] and ckpt["env_step"] == 80 and ckpt["at_episode_boundary"] and ckpt["workers"] == 2
    assert main(["train", "--out", str(run), "--resume", "--backend", "ray"]) == 0
    assert torch.equal(flat(Policy.load(run / "policy.pt").actor), process_weights)


class _DyingRayWorker(RayWorker):
    """Worker 2's Ray actor is killed (SIGKILL, as by the kernel's out-of-memory killer) as its third round starts."""

    def __init__(self, config: EnvConfig, seed: int, worker: int, exploration: Exploration,
                 hidden: tuple[int, ...]) -> None:
        super().__init__(config, seed, worker, exploration, hidden)
        self.rounds = 0

    def submit(self, actor_state: dict[str, torch.Tensor], n_steps: int, random_actions: bool = False) -> None:
        self.rounds += 1
        if self.worker == 2 and self.rounds == 3:
            os.kill(self.pid(), signal.SIGKILL)
        super().submit(actor_state, n_steps, random_actions)


def test_a_killed_ray_worker_is_one_error_after_a_checkpoint_that_resume_finishes_losing_nothing(
        tiny_toml: Path, process_weights: torch.Tensor, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    """The kill comes between episodes (after round 2): the command exits 1 with one line, and the resumed run loses
    only round 3 and ends as the run that was never interrupted."""
    often = tmp_path / "often.toml"
    often.write_text(TINY_TOML.replace("checkpoint_every = 40", "checkpoint_every = 10_000"))  # none periodic
    monkeypatch.setattr("character_rl.rl.ray_workers.RayWorker", _DyingRayWorker)
    run = tmp_path / "run"
    assert main(["train", "--config", str(often), "--out", str(run), "--backend", "ray"]) == 1
    err = capsys.readouterr().err
    assert "failed at env step 80; the run up to there is checkpointed" in err
    assert re.search(r"^error: worker 2: its Ray actor died \(.*\)$", err, flags=re.M), err  # one line
    ckpt = torch.load(run / RUN_CHECKPOINT, weights_only=False)
    assert ckpt["env_step"] == 80 and [s["episode"] for s in ckpt["worker_states"]] == [1, 1]
    monkeypatch.undo()
    assert main(["train", "--out", str(run), "--resume", "--backend", "ray"]) == 0
    assert torch.equal(flat(Policy.load(run / "policy.pt").actor), process_weights)


def test_more_ray_workers_than_the_cluster_has_cpus_are_refused_before_anything_starts(tiny_toml: Path,
                                                                                     tmp_path: Path) -> None:
    from character_rl.config import load_config

    config = replace(load_config(TrainConfig, preset="quick", file=tiny_toml), workers=3)
    with pytest.raises(ValueError, match=r"^--workers 3: each Ray worker reserves 1 CPU and the Ray cluster has 2; "
                                         r"give --workers 2 or fewer"):
        run_train(config, tmp_path / "run", progress=False, backend="ray")
    assert not (tmp_path / "run").exists()


@pytest.fixture
def one_torch_thread() -> Iterator[None]:
    """This process on one torch thread, so that each inference cell's Ray task reserves one CPU: both at once."""
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def twenty_files(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """20 small trajectory files (3 agents, no SUMO cars, 60 steps), each one episode of its own."""
    folder = tmp_path_factory.mktemp("trajectories")
    env = EnvConfig(n_agents=3, episode_steps=60, background=())
    df, meta = record_rollouts(small_policy(), env, RolloutSpec(episodes=20, steps=60, seed=1), progress=False)
    for episode in range(20):
        write_trajectories(df[df["episode"] == episode].assign(episode=0), meta, folder / f"run_{episode:02}.parquet")
    return folder


@pytest.mark.usefixtures("one_torch_thread")
def test_infer_through_ray_over_twenty_files_equals_the_sequential_run_row_for_row(twenty_files: Path,
                                                                                   tmp_path: Path) -> None:
    policy = tmp_path / "policy.pt"
    small_policy().save(policy)
    base = ["infer", "--policy", str(policy), *FAST, "--out"]
    sequential, through_ray = tmp_path / "sequential.csv", tmp_path / "ray.csv"
    assert main([*base, str(sequential), "--trajectories", str(twenty_files)]) == 0
    assert main([*base, str(through_ray), "--trajectories", str(twenty_files / "*.parquet"), "--backend", "ray"]) == 0
    assert through_ray.read_text() == sequential.read_text()
    table = pd.read_csv(sequential)
    assert table.columns[0] == "source" and len(table) == 20 * 3
    assert table["source"].unique().tolist() == [str(twenty_files / f"run_{e:02}.parquet") for e in range(20)]


@pytest.mark.usefixtures("one_torch_thread")
def test_an_interrupted_infer_over_many_files_goes_on_through_ray_after_its_finished_files(
        twenty_files: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import character_rl.inference.many as many

    policy = tmp_path / "policy.pt"
    small_policy().save(policy)
    files = [str(twenty_files / f"run_{e:02}.parquet") for e in range(5)]
    base = ["infer", "--policy", str(policy), *FAST, "--trajectories", f"{twenty_files}/run_0[0-4].parquet", "--out"]
    straight, out = tmp_path / "straight.csv", tmp_path / "characters.csv"
    assert main([*base, str(straight)]) == 0
    infer_file, calls = many.infer_file, []

    def interrupted(*args: object) -> object:
        calls.append(args[-2])  # the file, as listed
        if len(calls) == 3:
            raise KeyboardInterrupt
        return infer_file(*args)  # type: ignore[arg-type]

    monkeypatch.setattr(many, "infer_file", interrupted)
    assert main([*base, str(out)]) == 130 and calls == files[:3] and not out.exists()
    log = tmp_path / ".characters.csv.progress.jsonl"
    assert len(log.read_text().splitlines()) == 1 + 2  # the fingerprint and the first two files
    monkeypatch.setattr(many, "infer_file", infer_file)
    assert main([*base, str(out), "--backend", "ray"]) == 0  # the other three, as Ray tasks
    assert out.read_text() == straight.read_text() and not log.exists()


class _SlowToAdd:
    """A job log that is interrupted (Ctrl-C) as it is about to record its ``stop_at``-th job."""

    def __init__(self, log: JobLog, stop_at: int) -> None:
        self.log, self.stop_at, self.done = log, stop_at, log.done

    def add(self, key: str, row: dict[str, object]) -> None:
        if len(self.done) == self.stop_at:  # filed in memory, not yet on disk
            raise KeyboardInterrupt
        self.log.add(key, row)


def test_a_behaviour_sweep_through_ray_equals_the_sequential_one_and_resumes_after_an_interrupt(
        tmp_path: Path) -> None:
    env = EnvConfig(n_agents=3, background=())
    config = BehaviourConfig(values=(0.0, 0.5, 1.0, 1.5, 2.0), seeds=(0, 1, 2), steps=12, warmup_steps=2)
    jobs = sweep_jobs(env, config, (1.0, 0.5, 0.0))
    act = small_policy().act
    sequential = run_jobs(act, env, config, jobs, progress=False)
    path = tmp_path / "log.jsonl"
    with pytest.raises(KeyboardInterrupt):
        run_jobs(act, env, config, jobs, progress=False, log=_SlowToAdd(JobLog(path, {"test": 1}), 5),  # type: ignore[arg-type]
                 backend="ray")
    log = JobLog(path, {"test": 1})
    assert len(log.done) == 4  # kept; the runs still going were cancelled
    resumed = run_jobs(act, env, config, jobs, progress=False, log=log, backend="ray")
    pd.testing.assert_frame_equal(resumed, sequential)


def test_the_accuracy_estimates_through_ray_are_the_sequential_ones() -> None:
    config = AccuracyConfig(episodes=2, noise_episodes=1, steps=60, noise_levels=(0.1, 0.0),
                            estimator=EstimatorConfig(iterations=15, restarts=1))
    env = EnvConfig(n_agents=3, episode_steps=60, background=())
    policy = small_policy()
    recs, meta = record_episodes(policy, env, config, progress=False)
    sequential = estimate_noise_levels(policy, recs, meta, config, progress=False)
    through_ray = estimate_noise_levels(policy, recs, meta, config, progress=False, backend="ray")
    pd.testing.assert_frame_equal(through_ray, sequential)
    assert sequential.groupby("noise_std").size().to_dict() == {0.0: 6, 0.1: 3}


@pytest.mark.parametrize("command", ["train", "behaviour", "accuracy", "infer"])
def test_without_ray_installed_backend_ray_says_how_to_install_it(command: str, tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray: ImportError
    argv = {"train": ["--preset", "quick"], "behaviour": [], "accuracy": [],
            "infer": ["--trajectories", str(tmp_path / "none.parquet")]}[command]
    out = tmp_path / ("out.csv" if command == "infer" else "out")
    assert main([command, *argv, "--out", str(out), "--backend", "ray"]) == 2
    assert capsys.readouterr().err == ("error: --backend ray: Ray is not installed; install it with pip install "
                                       "'character-rl[ray]' (or pip install 'ray>=2.60,<2.61')\n")
    assert not out.exists()


def test_an_address_without_backend_ray_and_workers_0_with_it_are_refused(tmp_path: Path,
                                                                          capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "--out", str(tmp_path / "run"), "--address", "auto"]) == 2
    assert "error: --address: names the Ray cluster of --backend ray; give --backend ray with it" in \
        capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path / "run"), "--backend", "ray", "--workers", "0"]) == 2
    assert capsys.readouterr().err.startswith("error: --workers 0: collects in this process, which leaves --backend "
                                              "ray nothing to place")
    for address, message in (("127.0.0.1:1", "--address 127.0.0.1:1: no Ray cluster answers there ("),
                             ("head", "--address: give HOST:PORT of the Ray cluster's head")):
        with pytest.raises(ValueError, match=f"^{re.escape(message)}"):  # at once, not after Ray's minutes of retries
            check_reachable(address)
    assert main(["infer", "--trajectories", str(tmp_path / "*.csv"), "--out", str(tmp_path / "c.csv")]) == 2
    assert capsys.readouterr().err == f"error: --trajectories: no file matches '{tmp_path / '*.csv'}'\n"
    assert not (tmp_path / "run").exists()


def test_a_ray_cell_that_refuses_its_input_is_one_line(twenty_files: Path, tmp_path: Path) -> None:
    """A file the reader refuses, among good ones: the Ray task's ValueError comes back as it was raised."""
    from character_rl.inference.infer import InferConfig, run_infer

    folder = tmp_path / "files"
    folder.mkdir()
    (folder / "a.parquet").write_bytes((twenty_files / "run_00.parquet").read_bytes())
    (folder / "b.csv").write_text("not,a,trajectory\n1,2,3\n")
    config = InferConfig(folder, tmp_path / "c.csv", estimator=EstimatorConfig(iterations=15, restarts=1))
    with pytest.raises(ValueError, match=r"^'.*b\.csv': first line must start with") as error:
        run_infer(small_policy(), config, progress=False, backend="ray")
    assert "\n" not in str(error.value) and not (tmp_path / "c.csv").exists()
