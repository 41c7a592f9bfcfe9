"""The training command on real SUMO: a tiny run learns, checkpoints, resumes bit-identically, loads back."""

from __future__ import annotations

import csv
import json
import os
import signal
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from character_rl.analysis.training_curve import TRAINING_CURVE
from character_rl.cli import main
from character_rl.config import load_config
from character_rl.env.config import EnvConfig
from character_rl.rl.collect import (
    CHARACTER_STREAM,
    EpisodeRunner,
    Exploration,
    LocalWorker,
    ProcessWorker,
    Transitions,
    episode_seed,
)
from character_rl.rl.networks import Actor
from character_rl.rl.policy import RUN_CHECKPOINT, Policy
from character_rl.rl.policy_env import policy_env_config
from character_rl.rl.run_folder import (
    RunFolder,
    config_changes,
    read_checkpoint,
    reproduce_recipe,
    run_config,
)
from character_rl.rl.td3 import TD3Config
from character_rl.rl.train import TrainConfig, Trainer, TrainOutcome, run_train, train_config
from character_rl.scenario.population import BackgroundGroup
from tests.helpers import flat

PNG = b"\x89PNG\r\n\x1a\n"
ACTION_COLUMNS = slice(18, 20)  # of a stored transition: x (18 numbers), then the proto-action


def tiny_config(**changes: object) -> TrainConfig:
    """Two short episodes of 6 agents; updates from the second step on."""
    config = TrainConfig(
        env=EnvConfig(n_agents=6, episode_steps=40),
        td3=TD3Config(batch_size=32, hidden=(16, 16), relabel_fraction=0.5, decomposed_critic=True),
        total_env_steps=120, buffer_capacity=5_000, learning_starts=64, random_env_steps=10,
        updates_per_env_step=1.0, checkpoint_every=40, seed=3,
    )
    return replace(config, **changes)


def interrupt_at(trainer: Trainer, steps: set[int], signum: int = signal.SIGINT) -> None:
    """Send this process ``signum`` as the trainer collects the round after each of the env ``steps`` (in-process:
    while env step ``step + 1`` is played)."""
    collect = trainer._collect

    def collect_and_interrupt() -> Transitions:
        if trainer.env_step in steps:
            os.kill(os.getpid(), signum)
        return collect()

    trainer._collect = collect_and_interrupt  # type: ignore[method-assign]


def tensorboard_scalars(run: Path, tag: str) -> list[tuple[int, float]]:
    """(step, value) of every event of ``tag`` in the run's TensorBoard folder (skips without TensorBoard)."""
    accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    events = accumulator.EventAccumulator(str(run / "tensorboard")).Reload()
    return [(e.step, e.value) for e in events.Scalars(tag)]


def test_tiny_run_writes_metrics_checkpoint_policy_and_provenance(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr("character_rl.rl.run_folder.git_commit", lambda: "commit-at-start")
    monkeypatch.setattr("character_rl.rl.run_folder.git_tree_clean", lambda: True)
    # learning from step 65: every episode ends after an odd number of updates, a critic-only one
    trainer = Trainer(tiny_config(learning_starts=65), tmp_path / "run", progress=False)
    monkeypatch.setattr("character_rl.rl.run_folder.git_commit", lambda: "committed-while-training")
    try:
        trainer.run()
    finally:
        trainer.close()
    run = tmp_path / "run"
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert len(rows) == 3 and float(rows[-1]["env_step"]) == 120
    assert {"return_per_agent", "R1_mean", "R2_mean", "lane_request_rate", "critic_loss"} <= set(rows[-1])
    # every episode ended after updates, so each row carries the last actor update's loss (not NaN)
    assert all(np.isfinite(float(r["actor_loss"])) and np.isfinite(float(r["critic_loss"])) for r in rows[1:])
    policy = Policy.load(run / "policy.pt")
    x = np.zeros((5, 18), dtype=np.float32)
    assert policy.act(x).shape == (5, 2)
    provenance = json.loads((run / "provenance.json").read_text())
    assert provenance["seed"] == 3 and provenance["env_steps"] == 120
    assert set(provenance["versions"]) == {"character_rl", "torch", "numpy", "sumo", "python"}
    assert provenance["git_commit"] == "commit-at-start"  # the code the run started from
    assert provenance["reproduce"] == "not from a command alone: the run was started from Python, at commit-at-start"
    returns = tensorboard_scalars(run, "train/return_per_agent")
    assert [step for step, _ in returns] == [40, 80, 120]
    assert [value for _, value in returns] == pytest.approx([float(r["return_per_agent"]) for r in rows])


def test_interrupted_and_resumed_run_ends_with_the_same_weights(tmp_path: Path) -> None:
    """Learner, buffer, counters and the in-process collector's episode and noise stream are all checkpointed."""
    straight = Trainer(tiny_config(), tmp_path / "straight", progress=False)
    try:
        expected = flat(straight.run().actor)
        live = straight.td3.actor.mlp.flat.detach().clone()
    finally:
        straight.close()
    assert torch.equal(expected, live), "the saved policy is the learner's actor as it ended"
    first = Trainer(tiny_config(), tmp_path / "resumed", progress=False)
    interrupt_at(first, {50})  # a real SIGINT in the middle of the second episode (steps 40-79)
    try:
        first.run()  # plays that episode to its end, checkpoints there and stops
    finally:
        first.close()
    assert first.stop_signal == signal.SIGINT and first.env_step == 80
    assert not (tmp_path / "resumed" / "policy.pt").exists()
    with (tmp_path / "resumed" / "metrics.csv").open("a") as f:
        f.write("12,3")  # a row a hard kill cut short (env step 12 of 120...): dropped, not read as step 12
    second = Trainer(tiny_config(), tmp_path / "resumed", resume=True, progress=False)
    try:
        got = flat(second.run().actor)
    finally:
        second.close()
    assert torch.equal(expected, got)
    rows = list(csv.DictReader((tmp_path / "resumed" / "metrics.csv").open()))
    assert [float(r["env_step"]) for r in rows] == [40, 80, 120]
    assert [step for step, _ in tensorboard_scalars(tmp_path / "resumed", "train/episode")] == [40, 80, 120]


def test_a_second_signal_stops_at_once_and_the_run_resumes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    first = Trainer(tiny_config(), tmp_path / "run", progress=False)
    interrupt_at(first, {50, 52}, signal.SIGTERM)
    try:
        first.run()
    finally:
        first.close()
    assert first.env_step == 53 and first.stop_signal == signal.SIGTERM  # stopped in the episode
    assert "SIGTERM: stopping at the end of the running episode" in capsys.readouterr().err
    second = Trainer(tiny_config(), tmp_path / "run", resume=True, progress=False)
    try:
        second.run()
    finally:
        second.close()
    rows = list(csv.DictReader((tmp_path / "run" / "metrics.csv").open()))
    # the cut episode (1) is not replayed: the resumed run plays episode 2 from its start
    assert [int(float(r["episode"])) for r in rows] == [0, 2] and second.env_step == 120


def test_a_signal_during_the_time_limits_last_episode_still_lets_it_end(tmp_path: Path) -> None:
    trainer = Trainer(tiny_config(max_wall_minutes=1e-9), tmp_path / "run", progress=False)  # out of time at once
    interrupt_at(trainer, {10})
    try:
        trainer.run()
    finally:
        trainer.close()
    assert trainer.env_step == 40 and trainer.finished  # the first signal waits for the episode's end, as ever
    assert (tmp_path / "run" / "policy.pt").exists()  # a finished (timed-out) run saves its policy


def test_only_one_lane_per_step_is_supported() -> None:
    # the actor's tanh lane output spans [-1, 1]: for W >= 2 its bins would still be -1, 0, +1 only
    for w in (0, 2):
        with pytest.raises(ValueError, match=rf"lane_change_W: only 1 is supported .*got {w}"):
            EnvConfig(n_agents=6, episode_steps=40, lane_change_W=w)


def test_existing_run_without_resume_is_refused(tmp_path: Path) -> None:
    trainer = Trainer(tiny_config(total_env_steps=40), tmp_path / "run", progress=False)
    try:
        trainer.run()
    finally:
        trainer.close()
    with pytest.raises(ValueError, match="--resume"):
        Trainer(tiny_config(), tmp_path / "run", progress=False)
    with pytest.raises(ValueError, match="--resume: no checkpoint in"):
        Trainer(tiny_config(), tmp_path / "none", resume=True, progress=False)
    assert not (tmp_path / "none").exists()
    stale = tmp_path / "run" / ".checkpoint.pt.x1y2.tmp"  # left by a checkpoint write a hard kill cut short
    stale.write_bytes(b"partial")
    Trainer(tiny_config(total_env_steps=40), tmp_path / "run", resume=True, progress=False).close()
    assert not stale.exists() and (tmp_path / "run" / "checkpoint.pt").exists()


def test_presets_load_and_paper_preset_has_appendix_values() -> None:
    paper = load_config(TrainConfig, preset="paper")
    td3 = paper.td3
    assert (td3.policy_delay, td3.target_noise, td3.batch_size, td3.gamma, td3.tau) == (2, 0.2, 128, 0.99, 1e-3)
    assert (td3.sigma_acceleration, td3.sigma_lane, td3.actor_lr, td3.critic_lr) == (0.1, 0.6, 5e-4, 5e-4)
    assert td3.hidden == (64, 64) and paper.buffer_capacity == 4_000_000
    assert paper.total_env_steps == 3500 * 3000 and paper.env.episode_steps == 3000
    quick = load_config(TrainConfig, preset="quick")
    assert quick.env.background, "the quick preset trains against SUMO traffic"


def test_bad_config_gives_one_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[td3]\nbatch_sise = 12\n")
    assert main(["train", "--config", str(bad), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert "batch_sise" in err and "batch_size" in err
    assert main(["train", "--preset", "nope", "--out", str(tmp_path / "run")]) == 2
    assert "unknown preset" in capsys.readouterr().err
    bad.write_text('[[env.background]]\nlanes = [0]\n[env.background.vtype]\nid = "slow"\n')
    assert main(["train", "--config", str(bad), "--out", str(tmp_path / "run")]) == 2
    assert "config.env.background[0]: missing key(s) ['count']" in capsys.readouterr().err
    bad.write_text('[[env.background]]\ncount = 2\n[env.background.vtype]\nid = "slow"\nlane_change_model = "LC"\n')
    assert main(["train", "--config", str(bad), "--out", str(tmp_path / "run")]) == 2
    assert "lane_change_model must be one of SUMO's LC2013" in capsys.readouterr().err
    # a value out of range is named by its place in the file, like a value of the wrong type
    for text, named in (("[td3]\ngamma = 1.5\n", "error: config.td3.gamma: expected a number in [0, 1), got 1.5"),
                        ("[env]\nn_agents = 0\n", "error: config.env.n_agents: must be >= 1, got 0"),
                        ("total_env_steps = -3\n", "error: config.total_env_steps: must be >= 1, got -3"),
                        ("total_env_steps = 'x'\n", "error: config.total_env_steps: expected int")):
        bad.write_text(text)
        assert main(["train", "--config", str(bad), "--out", str(tmp_path / "run")]) == 2
        assert capsys.readouterr().err.startswith(named)
    assert not (tmp_path / "run").exists()  # nothing written for a refused config


@pytest.mark.parametrize(("changes", "message"), [
    ({"buffer_capacity": 1000, "learning_starts": 2000, "total_env_steps": 1000}, r"must be at most 1,000"),
    ({"total_env_steps": 10, "learning_starts": 100}, r"at most 60 \(the transitions"),  # 10 steps x 6 agents
    ({"learning_starts": -5}, r"^learning_starts: must be >= 0"),
    ({"random_env_steps": -5}, r"^random_env_steps: must be >= 0"),
    ({"max_wall_minutes": -1.0}, r"^max_wall_minutes: must be > 0"),
])
def test_a_config_that_could_never_learn_is_refused(changes: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        tiny_config(**changes)


def test_worker_processes_warm_up_randomly_and_resume_at_new_episodes(tmp_path: Path) -> None:
    """One SUMO worker process: the warm-up's actions are uniform random, as in-process; a resumed run starts
    new episodes instead of replaying the old ones (same seeds, same characters)."""
    config = tiny_config(workers=1, worker_chunk_steps=40, total_env_steps=80, random_env_steps=40,
                         learning_starts=20)
    first = Trainer(config, tmp_path / "run", progress=False)
    try:
        first.run()
        actions = first.buffer.state_dict()["rows"][:, ACTION_COLUMNS]  # in collection order, 6 agents a step
    finally:
        first.close()
    warm_up, acting = actions[: 40 * 6], actions[40 * 6 :]
    assert np.all(np.abs(warm_up) <= 1.0) and warm_up.std(axis=0).min() > 0.5  # uniform in [-1, 1]: std 0.58
    assert acting[:, 0].std() < 0.45  # the actor's acceleration plus noise of std 0.2
    second = Trainer(replace(config, total_env_steps=160), tmp_path / "run", resume=True, progress=False)
    try:
        second.run()
    finally:
        second.close()
    rows = list(csv.DictReader((tmp_path / "run" / "metrics.csv").open()))
    assert [int(float(r["episode"])) for r in rows] == [0, 1, 2, 3]  # the resumed worker went on at episode 2
    with pytest.raises(ValueError, match=r"written with 1 worker\(s\); resume with --workers 1, got 0"):
        Trainer(replace(config, workers=0, total_env_steps=240), tmp_path / "run", resume=True, progress=False)
    assert run_config(TrainConfig, tmp_path / "run").workers == 1  # the refused resume left the run's config as it was


def test_a_failing_worker_process_is_one_clear_error_before_anything_is_written(tmp_path: Path) -> None:
    config = tiny_config(workers=1, env=replace(tiny_config().env, scenario=str(tmp_path / "no_scenario")))
    with pytest.raises(ValueError, match=r"^worker 1: .*no_scenario"):
        Trainer(config, tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()  # the run never started: no folder left behind
    crowded = tiny_config(env=replace(tiny_config().env, background=(BackgroundGroup(40, lanes=(0,)),)))
    with pytest.raises(ValueError, match=r"^background: 40 SUMO cars are kept to lanes \[0\], which hold at most 35"):
        Trainer(crowded, tmp_path / "crowded", progress=False)
    assert not (tmp_path / "crowded").exists()


def test_a_resume_with_other_learner_options_or_buffer_names_each_before_starting(tmp_path: Path) -> None:
    run = tmp_path / "run"
    trainer = Trainer(tiny_config(total_env_steps=40), run, progress=False)
    try:
        trainer.run()
    finally:
        trainer.close()
    other = tiny_config(td3=replace(tiny_config().td3, relabel_fraction=0.0, batch_size=16))
    with pytest.raises(ValueError, match=r"^td3.batch_size \(checkpoint 32, now 16\), "
                                         r"td3.relabel_fraction \(checkpoint 0.5, now 0.0\): a run resumes only"):
        Trainer(other, run, resume=True, progress=False)
    with pytest.raises(ValueError, match=r"^buffer_capacity: the checkpoint's buffer has capacity 5,000; "
                                         r"resume with that value, got 6,000"):
        Trainer(tiny_config(buffer_capacity=6_000), run, resume=True, progress=False)


def test_any_worker_factory_stands_in_for_the_process_workers(tmp_path: Path) -> None:
    """The trainer needs only the Worker interface: in-process workers give the very run process workers give."""
    config = tiny_config(workers=1, worker_chunk_steps=40, total_env_steps=80, learning_starts=20)
    weights = []
    for name, factory in (("process", ProcessWorker), ("local", LocalWorker)):
        trainer = Trainer(config, tmp_path / name, progress=False, worker_factory=factory)
        try:
            weights.append(flat(trainer.run().actor))
        finally:
            trainer.close()
        assert isinstance(trainer.collectors[0], factory)
    assert torch.equal(weights[0], weights[1])


def test_a_failing_simulation_in_process_checkpoints_the_steps_before_it(tmp_path: Path,
                                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    config = tiny_config(checkpoint_every=10_000)
    trainer = Trainer(config, tmp_path / "run", progress=False)
    (collector,) = trainer.collectors
    assert isinstance(collector, LocalWorker)  # in-process collection is worker 0, in this process
    step, calls = collector.runner.core.step, []

    def failing_step(proto: np.ndarray) -> object:
        calls.append(1)
        if len(calls) == 50:
            raise RuntimeError("SUMO lost a vehicle")
        return step(proto)

    monkeypatch.setattr(collector.runner.core, "step", failing_step)
    try:
        with pytest.raises(RuntimeError, match="SUMO lost a vehicle"):
            trainer.run()
    finally:
        trainer.close()
    ckpt = torch.load(tmp_path / "run" / RUN_CHECKPOINT, weights_only=False)
    assert ckpt["env_step"] == 49 and not ckpt["at_episode_boundary"]
    assert ckpt["workers"] == 0 and [s["episode"] for s in ckpt["worker_states"]] == [2]  # 1 was running: the next


class _DyingWorker(ProcessWorker):
    """Worker 2 of a run is killed as its third round starts (as by the kernel's out-of-memory killer)."""

    def __init__(self, config: EnvConfig, seed: int, worker: int, exploration: Exploration,
                 hidden: tuple[int, ...]) -> None:
        super().__init__(config, seed, worker, exploration, hidden)
        self.worker, self.rounds = worker, 0

    def submit(self, actor_state: dict[str, torch.Tensor], n_steps: int, random_actions: bool = False) -> None:
        self.rounds += 1
        if self.worker == 2 and self.rounds == 3:
            self._proc.kill()
            self._proc.join()
        super().submit(actor_state, n_steps, random_actions)


def test_a_dying_worker_leaves_the_rounds_before_it_checkpointed_for_resume(tmp_path: Path,
                                                                            capsys: pytest.CaptureFixture[str]) -> None:
    config = tiny_config(workers=2, worker_chunk_steps=20, total_env_steps=160, checkpoint_every=10_000)
    trainer = Trainer(config, tmp_path / "run", progress=False, worker_factory=_DyingWorker)
    try:
        with pytest.raises(RuntimeError, match="died"):
            trainer.run()
    finally:
        trainer.close()
    assert "failed at env step 80; the run up to there is checkpointed" in capsys.readouterr().err
    ckpt = torch.load(tmp_path / "run" / RUN_CHECKPOINT, weights_only=False)
    assert ckpt["env_step"] == 80  # two rounds of two workers' 20 steps
    assert [s["episode"] for s in ckpt["worker_states"]] == [1, 1]  # both had ended their first episode
    resumed = Trainer(config, tmp_path / "run", resume=True, progress=False)
    try:
        assert resumed.env_step == 80 and len(resumed.buffer) == 80 * config.env.n_agents
        resumed.run()
    finally:
        resumed.close()
    assert resumed.env_step == 160 and (tmp_path / "run" / "policy.pt").exists()


def test_a_worker_process_survives_the_terminals_ctrl_c(tmp_path: Path) -> None:
    """Ctrl-C reaches every process of the group; the worker leaves the stop to the trainer."""
    config = tiny_config()
    worker = ProcessWorker(config.env, config.seed, 1, Exploration(0.1, 0.1), tuple(config.td3.hidden))
    try:
        actor_state = Actor(config.td3.hidden).state_dict()
        worker.submit(actor_state, 5)
        assert len(worker.result()) == 5 * config.env.n_agents
        os.kill(worker._proc.pid, signal.SIGINT)
        os.kill(worker._proc.pid, signal.SIGTERM)
        worker.submit(actor_state, 5)
        assert len(worker.result()) == 5 * config.env.n_agents
    finally:
        worker.close()


def test_a_bug_in_a_worker_process_comes_back_with_its_traceback() -> None:
    """Not a bad input (ValueError) but a bug: the trainer gets the worker's traceback, not one tidy line."""
    config = tiny_config()
    worker = ProcessWorker(config.env, config.seed, 1, Exploration(0.1, 0.1), tuple(config.td3.hidden))
    try:
        worker._conn.send(("collect",))  # a request without its arguments: a TypeError in the worker
        with pytest.raises(RuntimeError, match=r"(?s)^worker 1: .*the worker's traceback:\nTraceback .*TypeError"):
            worker.result()
        with pytest.raises(RuntimeError, match=r"^worker 1: "):  # and so on, until it is stopped
            worker.state()
    finally:
        worker.close()


def test_a_file_that_is_not_a_checkpoint_is_named(tmp_path: Path) -> None:
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "checkpoint.pt").write_text("garbage\n")
    with pytest.raises(ValueError, match=r"checkpoint.pt is not a training checkpoint \("):
        Trainer(tiny_config(), tmp_path / "run", resume=True, progress=False)
    torch.save({"format": "character-rl-policy"}, tmp_path / "run" / "checkpoint.pt")
    with pytest.raises(ValueError, match=r"is not a training checkpoint \(a policy file\?"):
        Trainer(tiny_config(), tmp_path / "run", resume=True, progress=False)


def test_resume_uses_the_runs_own_config_and_names_every_change(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    config = tiny_config(total_env_steps=40)
    trainer = Trainer(config, run, progress=False)
    try:
        trainer.run()
    finally:
        trainer.close()
    assert run_config(TrainConfig, run) == config  # config.json reads back as the run's config
    assert config_changes(run, config) == {}
    changed = replace(config, total_env_steps=80, env=replace(config.env, n_agents=4))
    assert config_changes(run, changed) == {"env.n_agents": (6, 4), "total_env_steps": (40, 80)}
    # the CLI without --preset/--config takes the run's own config: nothing changes, nothing left to do
    files = {name: (run / name).read_bytes() for name in ("checkpoint.pt", "policy.pt", "provenance.json")}
    assert main(["train", "--out", str(run), "--resume"]) == 0
    printed = capsys.readouterr().out
    assert "resuming with changes" not in printed and "the run is complete at 40 env steps" in printed
    assert all((run / name).read_bytes() == data for name, data in files.items())  # a complete run is left as is
    # --config over the run's own config (not over the quick preset): only its keys change
    more = tmp_path / "more.toml"
    more.write_text("total_env_steps = 80\n")
    assert main(["train", "--out", str(run), "--resume", "--config", str(more)]) == 0
    printed = capsys.readouterr().out
    assert "resuming with changes against the run's config.json: total_env_steps 40 -> 80" in printed
    assert run_config(TrainConfig, run) == replace(config, total_env_steps=80) and "trained 80 env steps" in printed
    # the quick preset differs from this tiny run: every difference is named before the checkpoint refuses it
    assert main(["train", "--out", str(run), "--resume", "--preset", "quick"]) == 2
    captured = capsys.readouterr()
    assert "resuming with changes" in captured.out and "env.n_agents 6 -> 12" in captured.out, captured.out


def test_train_config_takes_the_preset_or_the_runs_own_config_then_the_options_given(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run, quick = tmp_path / "run", load_config(TrainConfig, preset="quick")
    assert train_config(None, None, run, False, seed=None, workers=None) == quick  # None: an option not given
    assert train_config("paper", None, run, False, seed=4, workers=None) == replace(
        load_config(TrainConfig, preset="paper"), seed=4)
    often = tmp_path / "often.toml"
    often.write_text("checkpoint_every = 77\n")
    assert train_config(None, often, run, False, workers=2) == replace(quick, checkpoint_every=77, workers=2)
    assert not run.exists()  # nothing read or written for a new run
    RunFolder(run, tiny_config(), False, None, None).write_config(tiny_config())  # a run's own config.json
    # a resume without --preset takes it, --config's keys over it, the options over both, and names each change
    got = train_config(None, often, run, True, seed=7, workers=None)
    assert got == tiny_config(checkpoint_every=77, seed=7)
    assert capsys.readouterr().out == ("resuming with changes against the run's config.json: checkpoint_every "
                                       "40 -> 77, seed 3 -> 7\n")
    assert train_config(None, None, run, True, seed=None) == tiny_config() and capsys.readouterr().out == ""


def test_run_train_trains_once_and_then_says_how_a_finished_run_trains_on(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run, config = tmp_path / "run", tiny_config(max_wall_minutes=1e-9)  # out of time at once: one episode
    assert run_train(config, run, progress=False) == TrainOutcome(finished=True, stop_signal=None)
    assert "trained 40 env steps" in capsys.readouterr().out and (run / "policy.pt").exists()
    files = {name: (run / name).read_bytes() for name in ("checkpoint.pt", "policy.pt", "provenance.json")}
    assert run_train(config, run, resume=True, progress=False) == TrainOutcome(finished=True, stop_signal=None)
    assert ("the run reached its time limit (max_wall_minutes = 1e-09); to train on, resume with a --config that "
            "raises max_wall_minutes") in capsys.readouterr().out
    assert all((run / name).read_bytes() == data for name, data in files.items())  # a finished run is left as is


def test_the_command_line_goes_into_the_provenance(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("character_rl.rl.run_folder.git_commit", lambda: "c0ffee")  # also without a git checkout
    monkeypatch.setattr("character_rl.rl.run_folder.git_tree_clean", lambda: True)
    asked: list[str] = []  # the --config file, as if committed (a file of tmp_path is not: the next test)
    monkeypatch.setattr("character_rl.rl.run_folder.committed_file", lambda path: asked.append(str(path)) or True)
    config = tmp_path / "tiny.toml"
    config.write_text("total_env_steps = 40\nlearning_starts = 64\nbuffer_capacity = 5000\n"
                      "[env]\nn_agents = 6\nepisode_steps = 40\n[td3]\nbatch_size = 32\nhidden = [16, 16]\n")
    argv = ["train", "--config", str(config), "--out", str(tmp_path / "run"), "--seed", "2"]
    assert main(argv) == 0
    provenance = json.loads((tmp_path / "run" / "provenance.json").read_text())
    assert provenance["command"] == f"character-rl train --config {config} --out {tmp_path / 'run'} --seed 2"
    assert provenance["seed"] == 2 and "torch thread(s)" in provenance["trained_on"]
    assert provenance["cpu_capability"] == torch.backends.cpu.get_cpu_capability()  # e.g. AVX2, AVX512
    assert provenance["reproduce"].startswith("git checkout c0ffee")
    assert provenance["reproduce"].endswith(f"make install && .venv/bin/{provenance['command']}")
    assert asked == [str(config)]
    assert (tmp_path / "run" / TRAINING_CURVE).read_bytes()[:8] == PNG  # the train command draws the run's curve


@pytest.mark.usefixtures("clean_commit_abc")
def test_a_config_file_outside_the_commit_gives_no_recipe(tmp_path: Path) -> None:
    config = tmp_path / "tiny.toml"  # not a file of the repository
    config.write_text("total_env_steps = 40\nlearning_starts = 64\nbuffer_capacity = 5000\n"
                      "[env]\nn_agents = 6\nepisode_steps = 40\n[td3]\nbatch_size = 32\nhidden = [16, 16]\n")
    assert main(["train", "--config", str(config), "--out", str(tmp_path / "run")]) == 0
    recipe = json.loads((tmp_path / "run" / "provenance.json").read_text())["reproduce"]
    assert recipe == ("not from the commit alone: the command's --config file is not a committed file of abc "
                      "(the run's config.json holds every setting)")


@pytest.mark.usefixtures("clean_commit_abc")
def test_a_run_resumed_from_a_mid_episode_checkpoint_says_it_is_not_bit_for_bit(tmp_path: Path) -> None:
    """Two signals stop the run at once, in an episode; its resume starts the next episode."""
    run, cmd = tmp_path / "run", f"character-rl train --out {tmp_path / 'run'}"
    first = Trainer(tiny_config(), run, progress=False, command=cmd)
    interrupt_at(first, {50, 51})
    try:
        first.run()
    finally:
        first.close()
    assert first.env_step == 52 and not torch.load(run / "checkpoint.pt", weights_only=False)["at_episode_boundary"]
    recipe = _resumed_provenance(run, tiny_config())["reproduce"]
    assert recipe == ("not bit for bit: the run was resumed from a checkpoint written in the middle of an episode (a "
                      "second Ctrl-C, a failed simulation, or a periodic one with workers), whose episode was dropped; "
                      f"the nearest rerun: git checkout abc && make install && .venv/bin/{cmd}")


def test_the_train_command_exits_130_on_ctrl_c_with_a_checkpoint_that_resume_finishes(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    config = tmp_path / "tiny.toml"
    config.write_text("total_env_steps = 120\nlearning_starts = 64\nbuffer_capacity = 5000\n"
                      "[env]\nn_agents = 6\nepisode_steps = 40\n[td3]\nbatch_size = 32\nhidden = [16, 16]\n")
    collect, sent = Trainer._collect, []

    def collect_and_interrupt(self: Trainer) -> Transitions:
        if self.env_step == 50 and not sent:  # a real SIGINT (Ctrl-C) in the second episode (steps 40-79)
            sent.append(self.env_step)
            os.kill(os.getpid(), signal.SIGINT)
        return collect(self)

    monkeypatch.setattr(Trainer, "_collect", collect_and_interrupt)
    run = tmp_path / "run"
    assert main(["train", "--config", str(config), "--out", str(run)]) == 130  # 128 + SIGINT, as the shell says
    assert sent == [50] and (run / "checkpoint.pt").exists() and not (run / "policy.pt").exists()
    assert [float(r["env_step"]) for r in csv.DictReader((run / "metrics.csv").open())] == [40, 80]
    assert (run / TRAINING_CURVE).read_bytes()[:8] == PNG  # drawn for a stopped run too
    assert main(["train", "--out", str(run), "--resume"]) == 0
    assert [float(r["env_step"]) for r in csv.DictReader((run / "metrics.csv").open())] == [40, 80, 120]
    assert Policy.load(run / "policy.pt").act(np.zeros((1, 18), dtype=np.float32)).shape == (1, 2)


def test_the_reproduce_recipe_names_a_commit_only_when_it_holds_the_code() -> None:
    def seg(commit: str = "abc", clean: bool = True, config: object = "A", committed: bool = True,
            mid_episode: bool = False) -> dict[str, object]:
        return {"commit": commit, "clean": clean, "config": config, "config_file_committed": committed,
                "resumed_mid_episode": mid_episode}

    cmd = "character-rl train --out r"
    assert reproduce_recipe([seg(), seg()], cmd) == f"git checkout abc && make install && .venv/bin/{cmd}"
    assert reproduce_recipe([seg(clean=False), seg()], cmd) == (
        "not from a commit alone: the run started from abc with uncommitted changes")
    assert reproduce_recipe([seg(), seg(commit="def", clean=False)], cmd) == (
        "not from a commit alone: the run was resumed from def with uncommitted changes")
    assert "git checkout" not in reproduce_recipe([seg(commit="unknown")], cmd)
    assert "from Python" in reproduce_recipe([seg()], None)
    assert reproduce_recipe([seg(), seg(commit="def")], cmd) == (
        "not from one commit: the run started from abc and was resumed from def")
    assert "another config" in reproduce_recipe([seg(), seg(config="B")], cmd)
    assert "--config file is not a committed file of abc" in reproduce_recipe([seg(committed=False), seg()], cmd)
    assert reproduce_recipe([seg(), seg(committed=False)], cmd).startswith("git checkout")  # the first one's counts
    assert reproduce_recipe([seg(), seg(mid_episode=True)], cmd).startswith("not bit for bit")


def _interrupted_run(run: Path, command: str) -> None:
    """The tiny config's run in ``run``, from a clean commit "abc", stopped by a SIGINT at env step 50."""
    first = Trainer(tiny_config(), run, progress=False, command=command)
    interrupt_at(first, {50})
    try:
        first.run()
    finally:
        first.close()


def _resumed_provenance(run: Path, config: TrainConfig) -> dict[str, object]:
    """The provenance of the run in ``run`` resumed to its end with ``config``."""
    second = Trainer(config, run, resume=True, progress=False, command="ignored")
    try:
        second.run()
    finally:
        second.close()
    return json.loads((run / "provenance.json").read_text())


@pytest.fixture
def clean_commit_abc(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("character_rl.rl.run_folder.git_commit", lambda: "abc")
    monkeypatch.setattr("character_rl.rl.run_folder.git_tree_clean", lambda: True)


@pytest.mark.usefixtures("clean_commit_abc")
def test_a_run_resumed_as_it_was_keeps_its_first_commands_recipe(tmp_path: Path) -> None:
    cmd = f"character-rl train --out {tmp_path / 'run'}"
    _interrupted_run(tmp_path / "run", cmd)
    recipe = _resumed_provenance(tmp_path / "run", tiny_config())["reproduce"]
    assert recipe == f"git checkout abc && make install && .venv/bin/{cmd}"  # the first run's command


@pytest.mark.usefixtures("clean_commit_abc")
def test_a_run_resumed_otherwise_says_why_it_has_no_recipe(tmp_path: Path) -> None:
    run = tmp_path / "run"
    _interrupted_run(run, f"character-rl train --out {run}")
    ckpt = torch.load(run / "checkpoint.pt", weights_only=False)
    longer = tiny_config(total_env_steps=160)
    recipe = _resumed_provenance(run, longer)["reproduce"]
    assert recipe == "not from one command: the run was resumed with another config (its config.json), at abc"
    # a checkpoint from before segment records is one of the earlier layout
    torch.save({k: v for k, v in ckpt.items() if k != "segments"}, run / "checkpoint.pt")
    with pytest.raises(ValueError, match=r"up to tag experiments-2026-12, commit dc1f3c9; resume it with that"):
        Trainer(longer, run, resume=True, progress=False)


def test_a_checkpoint_of_the_earlier_layout_is_refused_naming_the_version_that_resumes_it(tmp_path: Path) -> None:
    """Before collection went through a worker, an in-process checkpoint held the collector's state as
    ``runner_episode`` and ``rng`` and had no ``workers``; its learner's config holds options removed since."""
    run = tmp_path / "run"
    _interrupted_run(run, f"character-rl train --out {run}")
    ckpt = torch.load(run / RUN_CHECKPOINT, weights_only=False)
    (state,) = ckpt.pop("worker_states")
    del ckpt["workers"]
    ckpt.update(runner_episode=state["episode"], rng=state["rng"], worker_states=[])
    torch.save(ckpt, run / RUN_CHECKPOINT)
    with pytest.raises(ValueError, match=r"^--resume: .* up to tag experiments-2026-12, commit dc1f3c9; resume it "
                                         r"with that version \(git checkout dc1f3c9\)$"):
        read_checkpoint(run / RUN_CHECKPOINT)


def test_the_presets_ship_in_the_package_and_only_their_names_find_them() -> None:
    from character_rl.config import preset_path
    from character_rl.paths import PACKAGE_DIR

    assert preset_path("quick") == PACKAGE_DIR / "presets" / "quick.toml"  # in the wheel too (tests/test_install.py)
    with pytest.raises(ValueError, match=r"^preset: unknown preset '\.\./presets/quick'; known presets: .*\bquick$"):
        preset_path("../presets/quick")


def test_an_episodes_characters_come_from_their_own_stream_not_the_placements() -> None:
    env = EnvConfig(n_agents=6, episode_steps=5)
    runner = EpisodeRunner(env, seed=3, worker=1)
    try:
        runner.start_episode()
        seed = episode_seed(3, 1, 0)
        own = env.character_space.sample(np.random.default_rng([seed, CHARACTER_STREAM]), 6)
        placements = env.character_space.sample(np.random.default_rng(seed), 6)  # what RingTraffic.reset draws from
        np.testing.assert_array_equal(runner.core.characters, own)
        assert not np.allclose(runner.core.characters, placements)
    finally:
        runner.core.close()


def test_collected_transitions_chain_and_the_time_limit_is_no_terminal() -> None:
    runner = EpisodeRunner(EnvConfig(n_agents=6, episode_steps=40), seed=3)
    rng = np.random.default_rng(0)
    try:
        tr = runner.run(lambda x: rng.uniform(-1, 1, (len(x), 2)), 40)
    finally:
        runner.close()
    assert tr.obs.shape == (40 * 6, 18) and tr.env_steps == 40 and len(tr.episodes) == 1 and tr.at_episode_boundary
    assert tr.terminated.sum() == 0  # truncated at T, not terminated: the critic bootstraps through it (time limit)
    np.testing.assert_array_equal(tr.next_obs[:-6], tr.obs[6:])  # step t's next observation is step t+1's


def test_a_trainer_gives_back_torchs_thread_count(tmp_path: Path) -> None:
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        Trainer(tiny_config(total_env_steps=40), tmp_path / "run", progress=False).close()  # trains on 1 thread
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize(("changes", "needle"), [
    ({"updates_per_env_step": float("nan")}, r"updates_per_env_step: must be a finite number >= 0, got nan"),
    ({"updates_per_env_step": float("inf")}, r"updates_per_env_step: must be a finite number >= 0, got inf"),
    ({"env": EnvConfig(seed=5)}, r"env.seed: training seeds every episode from the run's seed .* got 5"),
])
def test_a_training_option_that_cannot_work_is_refused_up_front(changes: dict[str, object], needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        tiny_config(**changes)


def test_ctrl_c_and_resume_with_two_worker_processes_end_with_the_uninterrupted_runs_weights(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``train --workers 2``: a SIGINT in the second round (each worker 20 steps into its first 40-step episode)
    stops the run after that round, with both workers between episodes; ``--resume`` then plays rounds 3 and 4 and
    ends with the very weights of the run that was never interrupted."""
    config = tmp_path / "tiny.toml"
    config.write_text("total_env_steps = 160\nlearning_starts = 64\nrandom_env_steps = 10\nbuffer_capacity = 5000\n"
                      "checkpoint_every = 40\nworker_chunk_steps = 20\nseed = 3\n"
                      "[env]\nn_agents = 6\nepisode_steps = 40\n"
                      "[td3]\nbatch_size = 32\nhidden = [16, 16]\nrelabel_fraction = 0.5\ndecomposed_critic = true\n")
    straight, run = tmp_path / "straight", tmp_path / "run"
    assert main(["train", "--config", str(config), "--out", str(straight), "--workers", "2"]) == 0
    collect, sent = Trainer._collect, []

    def collect_and_interrupt(self: Trainer) -> Transitions:
        if self.env_step == 40 and not sent:  # round 2 of 4 (2 workers x 20 env steps a round)
            sent.append(self.env_step)
            os.kill(os.getpid(), signal.SIGINT)
        return collect(self)

    monkeypatch.setattr(Trainer, "_collect", collect_and_interrupt)
    assert main(["train", "--config", str(config), "--out", str(run), "--workers", "2"]) == 130
    ckpt = torch.load(run / RUN_CHECKPOINT, weights_only=False)
    assert sent == [40] and ckpt["env_step"] == 80 and ckpt["at_episode_boundary"]
    assert [s["episode"] for s in ckpt["worker_states"]] == [1, 1] and not (run / "policy.pt").exists()
    assert main(["train", "--out", str(run), "--resume"]) == 0
    assert torch.equal(flat(Policy.load(run / "policy.pt").actor), flat(Policy.load(straight / "policy.pt").actor))
    rows = csv.DictReader((run / "metrics.csv").open())
    episodes = [(int(float(r["env_step"])), int(float(r["episode"]))) for r in rows]
    assert episodes == [(80, 0), (80, 0), (160, 1), (160, 1)]  # each worker's episodes 0 and 1, none replayed


def test_episodes_on_a_roundabout_count_the_trips_that_reached_their_exit(roundabout: Path) -> None:
    """metrics.csv's ``trips_completed``: trips ended at their exit (a trip that ends otherwise is a crash); the ring
    has none."""
    runner = EpisodeRunner(EnvConfig(scenario=str(roundabout), n_agents=4, episode_steps=900, background=()), seed=0)
    try:
        tr = runner.run(lambda x: np.tile([1.0, 0.0], (len(x), 1)), 900)  # full throttle, lanes kept
    finally:
        runner.close()
    (episode,) = tr.episodes
    assert episode["crashes"] == 0 and episode["trips_completed"] >= 4  # every agent reached its exit at least once
    ring = EpisodeRunner(EnvConfig(n_agents=3, episode_steps=5), seed=0)
    try:
        assert ring.run(lambda x: np.zeros((len(x), 2)), 5).episodes[0]["trips_completed"] == 0
    finally:
        ring.close()


def test_a_training_with_route_inputs_writes_a_policy_of_20_inputs_that_drives_there(roundabout: Path,
                                                                                     tmp_path: Path) -> None:
    """``env.route_inputs``: the learner, its buffer and the policy file take 20 numbers; the policy's env is the
    route-input env, whose observations it acts on."""
    env = EnvConfig(scenario=str(roundabout), n_agents=4, episode_steps=40, background=(), route_inputs=True)
    trainer = Trainer(tiny_config(env=env), tmp_path / "run", progress=False)
    try:
        trainer.run()
        assert trainer.buffer.state_dict()["rows"].shape[1] == 20 + 2 + 4 + 20 + 1
    finally:
        trainer.close()
    policy = Policy.load(tmp_path / "run" / "policy.pt")
    assert policy.route_inputs and policy.act(np.zeros((3, 20), dtype=np.float32)).shape == (3, 2)
    with pytest.raises(ValueError, match=r"\[B, 20\].*route inputs"):
        policy.act(np.zeros((3, 18), dtype=np.float32))
    assert policy_env_config(policy).route_inputs and not policy_env_config(Policy.default()).route_inputs
