"""Things several test files share: small policies, synthetic rings and their metadata, scripts, SUMO sessions."""

from __future__ import annotations

import functools
import importlib.util
import sys
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import torch
from torch import nn

from character_rl.env.layout import CharacterSpace
from character_rl.env.observation import ring_neighbours
from character_rl.inference.smoothing import SmootherConfig
from character_rl.rl.networks import Actor
from character_rl.rl.policy import Policy
from character_rl.scenario.files import read_scenario
from character_rl.sim.session import SumoSession
from character_rl.trajectories.drive import Recording
from character_rl.trajectories.schema import TrajectoryMeta

ROOT = Path(__file__).resolve().parents[1]

DT = 0.1
RING_M = 300.0
META = TrajectoryMeta(dt_s=DT, v_max_mps=10.0, sensing_range_m=RING_M, n_lanes=3, a_min_mps2=-1.0, a_max_mps2=1.0,
                      character_space=CharacterSpace(), safety=None, source="rollout", scenario="synthetic")
"""Synthetic 3-lane 300 m trajectories, recorded without a safety layer."""
PER_VEHICLE = SmootherConfig(scene=False)  # each vehicle's own rows alone, though the ring names the neighbours

# characters.csv as docs/inference.md ("Output: characters.csv") lists its columns
DOCUMENTED_ESTIMATE_COLUMNS = ("vehicle_id", "c1", "c2", "c3", "c1_se", "c2_se", "c3_se", "nll_per_sample",
                               "n_samples", "iterations", "converged", "restarts")
DOCUMENTED_TRUTH_COLUMNS = ("true_c1", "true_c2", "true_c3", "abs_err_c1", "abs_err_c2", "abs_err_c3")


def meta_with(**changes: Any) -> TrajectoryMeta:
    """:data:`META` with some fields changed (e.g. ``n_lanes``, ``safety``)."""
    return replace(META, **changes)


def small_policy(metadata: dict[str, Any] | None = None, seed: int = 0) -> Policy:
    """A seeded random [16, 16] actor on the default C, as a Policy (``metadata``: e.g. the env it 'trained' in)."""
    actor = Actor((16, 16), generator=torch.Generator().manual_seed(seed))
    return Policy(actor, CharacterSpace(), {"test": True} if metadata is None else metadata)


def flat(module: nn.Module) -> torch.Tensor:
    """All of a module's parameters as one detached vector."""
    return torch.cat([p.detach().reshape(-1) for p in module.parameters()])


@functools.cache
def load_script(path: Path) -> ModuleType:
    """A script of the repository (benchmarks/, runners/) loaded as a module, once."""
    spec = importlib.util.spec_from_file_location(path.stem, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # where dataclasses look up the module's names
    spec.loader.exec_module(module)
    return module


def scenario_session(scenario: Path, with_vehicles: bool = True, **options: Any) -> SumoSession:
    """A SUMO session of a scenario folder: its net and routes (and, by default, its vehicles file)."""
    files = read_scenario(scenario)["files"]
    routes = [scenario / files["routes"]] + ([scenario / files["vehicles"]] if with_vehicles else [])
    return SumoSession(scenario / files["net"], routes, **options)


def drive_ring(position: np.ndarray, lane: np.ndarray, speed: np.ndarray, n_lanes: int, steps: int,
               accel: Callable[[int], np.ndarray] | None = None,
               changes: dict[int, tuple[int, int]] | None = None) -> Recording:
    """Cars 5 m long on a ``RING_M`` ring, observed by the env's own ``ring_neighbours`` at every step, then moved
    with the new speed (SUMO's kinematics): speed + ``accel(step)`` dt clipped to [0, 10] m/s (constant without
    ``accel``); ``changes``: step -> (car, its new lane) after that step's move."""
    position, lane, speed = (np.array(a, dtype=dtype) for a, dtype in ((position, float), (lane, int), (speed, float)))
    n, obs, neighbours = len(position), [], []
    for step in range(steps + 1):
        seen, who = ring_neighbours(position, lane, speed, np.full(n, 5.0), RING_M, n_lanes, RING_M)
        obs.append(seen)
        neighbours.append(who)
        if accel is not None:
            speed = np.clip(speed + accel(step) * DT, 0.0, 10.0)
        position = np.mod(position + speed * DT, RING_M)
        if changes and step in changes:
            car, to = changes[step]
            lane[car] = to
    return Recording(vehicle_ids=[f"car{i}" for i in range(n)], is_agent=np.ones(n, dtype=bool),
                     characters=np.full((n, 3), np.nan), v_target_mps=np.full(n, 3.5), obs_phys=np.array(obs),
                     proto=np.full((steps, n, 2), np.nan), dt_s=DT, neighbours=np.array(neighbours))


def ring_recording(steps: int = 400, seed: int = 0) -> Recording:
    """Nine cars on a 3-lane 300 m ring: smooth accelerations, three lanes of different pace, four lane changes."""
    rng = np.random.default_rng(seed)
    n = 9
    lane = np.repeat([0, 1, 2], 3)
    position = rng.permutation(np.linspace(0.0, RING_M, n, endpoint=False)) + rng.uniform(0, 5, n)
    speed = 2.0 + 1.5 * lane + rng.uniform(0.0, 0.5, n)
    phase, period = rng.uniform(0, 2 * np.pi, n), rng.uniform(8.0, 20.0, n)

    def accel(step: int) -> np.ndarray:
        return 0.4 * np.sin(2 * np.pi * step * DT / period + phase)

    # after step 80 car 0 moves from lane 0 to 1, after 150 car 4 from 1 to 0, car 8 from 2 to 1, car 1 from 0 to 1
    return drive_ring(position, lane, speed, 3, steps, accel, {80: (0, 1), 150: (4, 0), 230: (8, 1), 300: (1, 1)})


def record_rollout(scenario: Path, out: Path, agents: int, steps: int, seed: int = 0) -> Path:
    """``character-rl rollout`` of the shipped policy on ``scenario`` into ``out``."""
    from character_rl.cli import main

    assert main(["rollout", "--scenario", str(scenario), "--agents", str(agents), "--steps", str(steps), "--seed",
                 str(seed), "--out", str(out)]) == 0
    return out
