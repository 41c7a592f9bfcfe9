"""The paper's protocol (section 5, appendix J; SPEC §10): EFT against the plain policy with n groups of characters.

For every number of groups n and run r: the agents (on a ring 21, the paper's |E|; on a roundabout as many as the
policy trained with, who make trips among the scenario's SUMO flows) are split into n groups as equal as the
count allows, each group's character is drawn uniformly from C, and one episode of T steps is driven in each mode,
every agent in that mode, with the same draws and the same SUMO seed for every mode (paired). A run's score is
the episode reward per agent (each agent's summed reward over the episode, all its trips on a roundabout,
averaged over the agents); :mod:`~character_rl.eft.report`
summarises them over runs and beside the paper's Table 2. Every finished episode is kept in a job log in the
output folder: an interrupted protocol, run again with the same arguments, goes on after it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from character_rl.atomic import atomic_output, write_csv
from character_rl.eft.agent import EftDriver, check_policy, drive_episode
from character_rl.eft.config import MODES, EftConfig, check_modes
from character_rl.eft.report import markdown, plot, summarise
from character_rl.env.config import EnvConfig
from character_rl.env.layout import CharacterSpace
from character_rl.env.network import make_traffic
from character_rl.joblog import JobLog, fingerprint
from character_rl.paths import output_folder
from character_rl.rl.policy import Policy, torch_threads
from character_rl.scenario import kind_of
from character_rl.scenario import load as load_scenario

FILES = {"runs": "eft_runs.csv", "table": "eft_table.csv", "markdown": "eft_table.md", "figure": "eft.png"}
PROGRESS_LOG = ".eft_progress.jsonl"
PAPER_AGENTS = 21  # the paper's |E|, the learning agents alone on the ring


@dataclass(frozen=True)
class ProtocolConfig:
    """The protocol: numbers of groups, runs per number, modes, steps T per episode (0.1 s each), learning agents,
    seed of the draws, the EFT settings; ``modes`` and ``agents`` left None are the world's (:func:`for_world`).
    ``background``: keep the env's SUMO cars on a ring (the paper has none); a roundabout's traffic is its
    scenario's SUMO flows, always kept."""

    groups: tuple[int, ...] = (1, 2, 3, 4, 5)
    runs: int = 10
    modes: tuple[str, ...] | None = None
    steps: int = 3000
    agents: int | None = None
    seed: int = 0
    background: bool = False
    eft: EftConfig = field(default_factory=EftConfig)

    def __post_init__(self) -> None:
        for name, low in (("runs", 1), ("steps", 1), ("agents", 1), ("seed", 0)):
            value = getattr(self, name)
            if (name != "agents" or value is not None) and (
                    isinstance(value, bool) or not isinstance(value, int) or value < low):
                raise ValueError(f"eft.{name}: must be an integer >= {low}, got {value!r}")
        groups, agents = self.groups, self.n_agents
        if (not groups or len(set(groups)) != len(groups)
                or not all(isinstance(n, int) and 1 <= n <= agents for n in groups)):
            raise ValueError(f"eft.groups: distinct integers in 1..{agents} (the agents), got {list(groups)}")
        if self.modes is not None:
            if not self.modes or len(set(self.modes)) != len(self.modes):
                raise ValueError(f"eft.modes: distinct modes of {', '.join(MODES)}, got {list(self.modes)}")
            check_modes(self.modes, "eft.modes")

    @property
    def n_agents(self) -> int:
        """The learning agents: ``agents``, or the paper's :data:`PAPER_AGENTS` where no world has set them."""
        return PAPER_AGENTS if self.agents is None else self.agents

    @property
    def mode_list(self) -> tuple[str, ...]:
        """The modes: ``modes``, or all of :data:`MODES` where no world has set them."""
        return MODES if self.modes is None else self.modes


def for_world(config: ProtocolConfig, env: EnvConfig) -> ProtocolConfig:
    """``config`` with what it leaves to the world of ``env`` set: the agents (on a ring the paper's
    :data:`PAPER_AGENTS`, on a roundabout ``env``'s: the policy's training count, as many as its entry arms hold)
    and the modes (every one of :data:`MODES`, on either world)."""
    ring = kind_of(env.scenario) == "ring"
    agents = config.agents or (PAPER_AGENTS if ring else env.n_agents)
    return replace(config, modes=config.modes or MODES, agents=agents)


def group_sizes(agents: int, groups: int) -> np.ndarray:
    """Sizes of ``groups`` groups of ``agents`` as equal as the count allows (the first ones one larger)."""
    return np.array([len(part) for part in np.array_split(np.arange(agents), groups)], dtype=np.int64)


def draw(config: ProtocolConfig, space: CharacterSpace, groups: int, run: int) -> tuple[np.ndarray, int]:
    """The characters [agents, 3] (each group's drawn uniformly from C, members contiguous) and the SUMO seed of
    run ``run`` with ``groups`` groups; the same for every mode."""
    rng = np.random.default_rng([config.seed, groups, run])
    chars = space.sample(rng, groups)
    members = np.repeat(np.arange(groups), group_sizes(config.n_agents, groups))
    return chars[members], int(rng.integers(2**31 - 1))


def protocol_env(env: EnvConfig, config: ProtocolConfig) -> EnvConfig:
    """``env`` with the protocol's agents and episode length (and without SUMO cars unless ``background``)."""
    return replace(env, n_agents=config.n_agents, episode_steps=config.steps,
                   background=env.background if config.background else ())


Job = tuple[int, int, str]  # (groups, run, mode)


def jobs_of(config: ProtocolConfig) -> list[Job]:
    """Every episode, run by run so that an interrupted protocol leaves whole pairs."""
    return [(n, r, m) for n in config.groups for r in range(config.runs) for m in config.mode_list]


def run_jobs(policy: Policy, env: EnvConfig, config: ProtocolConfig, log: JobLog | None = None,
             progress: bool = True) -> pd.DataFrame:
    """One row per episode of :func:`jobs_of` (those in ``log`` taken from it, new ones added to it as they end):
    groups, run, mode, the SUMO seed, the episode reward per agent (mean and std over the agents), the steps
    driven, the trips ended at their exits (0 on a ring), the online estimates' mean error (``inferred``), and the
    episode's wall time (s)."""
    check_policy(policy)
    jobs = jobs_of(config)
    done = {} if log is None else log.done
    keys = [JobLog.key(*job) for job in jobs]
    todo = [(key, job) for key, job in zip(keys, jobs, strict=True) if key not in done]
    if todo:
        core = make_traffic(env)
        bar = tqdm(total=len(jobs) * config.steps, initial=(len(jobs) - len(todo)) * config.steps, unit="step",
                   desc="eft protocol", disable=not progress)
        try:
            with torch_threads(1):  # rows of 21 agents: one thread is the fastest (trajectories/drive.py)
                for key, (n, run, mode) in todo:
                    bar.set_postfix(groups=n, run=run, mode=mode, refresh=False)
                    chars, seed = draw(config, policy.character_space, n, run)
                    driver = EftDriver(core, policy, [mode] * config.n_agents, config.eft)
                    start = time.perf_counter()
                    episode = drive_episode(driver, seed, chars, np.full(config.n_agents, env.v_target_mps),
                                            config.steps, bar.update)
                    row = {"groups": n, "run": run, "mode": mode, "seed": seed,
                           "reward_per_agent": float(episode.reward.mean()),
                           "reward_std_agents": float(episode.reward.std()), "steps": episode.steps,
                           "trips": episode.trips, "inferred_mae": episode.inferred_mae,
                           "wall_s": time.perf_counter() - start}
                    done[key] = row
                    if log is not None:
                        log.add(key, row)
        finally:
            bar.close()
            core.close()
    return pd.DataFrame([done[key] for key in keys])


@dataclass(frozen=True)
class ProtocolResult:
    """What :func:`run_protocol` found: every episode, the summary per (groups, mode), the markdown tables, and
    the files written, by name."""

    runs: pd.DataFrame
    summary: pd.DataFrame
    text: str
    files: dict[str, Path]


def run_protocol(policy: Policy, env: EnvConfig, config: ProtocolConfig | None = None, out: str | Path = "eft",
                 progress: bool = True) -> ProtocolResult:
    """The ``eft`` job: drive the protocol (module docstring) with ``policy`` in ``env`` (its agent count and
    episode length set by ``config``) and write :data:`FILES` into the folder ``out``."""
    check_policy(policy)
    config = for_world(config or ProtocolConfig(), env)  # the world's modes and agents, before any output
    env = protocol_env(env, config)
    load_scenario(env.scenario).check(env, "--scenario")
    folder = output_folder(out)
    log = JobLog(folder / PROGRESS_LOG, fingerprint(policy.actor.mlp.flat, config=config, env=env))
    if log.done and progress:
        print(f"resuming: {len(log.done)} episode(s) already done in {folder}")
    runs = run_jobs(policy, env, config, log, progress)
    summary = summarise(runs)
    text = markdown(summary, config.mode_list, config.steps)
    files = {name: folder / file for name, file in FILES.items()}
    write_csv(runs, files["runs"])
    write_csv(summary, files["table"])
    with atomic_output(files["markdown"]) as tmp:
        tmp.write_text(text, encoding="utf-8")
    plot(summary, files["figure"], config.steps)
    log.remove()
    return ProtocolResult(runs, summary, text, files)
