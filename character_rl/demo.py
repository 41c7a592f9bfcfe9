"""`make demo`: the pipeline on the shipped default scenario."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from character_rl.scenario.files import read_scenario
from character_rl.sim.session import SumoSession


def run_sumo_episode(scenario: Path, seed: int, steps: int) -> dict[str, float]:
    """Drive the scenario's own population with SUMO for ``steps`` steps; return a summary."""
    files = read_scenario(scenario)["files"]
    routes = [scenario / files["routes"], *([scenario / files["vehicles"]] if "vehicles" in files else [])]
    speeds, lane_changes, collisions = [], 0, 0
    start = time.perf_counter()
    with SumoSession(scenario / files["net"], routes, seed=seed) as sim:
        sim.step()
        for vid in sim.api.vehicle.getIDList():
            sim.subscribe(vid)
        previous = sim.read_vehicles()
        for _ in tqdm(range(steps), desc="SUMO episode", unit="step", leave=False):
            collisions += len(sim.step())
            state = sim.read_vehicles()
            same = [previous.index[v] for v in state.ids if v in previous.index]
            lane_changes += int(np.sum(state.lane_index[: len(same)] != previous.lane_index[same]))
            speeds.append(state.speed_mps.mean())
            previous = state
    return {
        "vehicles": float(len(previous)),
        "mean_speed_mps": float(np.mean(speeds)),
        "lane_changes": float(lane_changes),
        "collisions": float(collisions),
        "steps_per_s": steps / (time.perf_counter() - start),
    }


def run_demo(scenario: Path, out: Path, seed: int = 0, steps: int = 3000) -> None:
    """Run one episode of the default scenario and print a short summary."""
    summary = run_sumo_episode(scenario, seed, steps)
    print(f"scenario {scenario}: {int(summary['vehicles'])} vehicles, {steps} steps of 0.1 s")
    print(f"  mean speed      {summary['mean_speed_mps']:.2f} m/s")
    print(f"  lane changes    {int(summary['lane_changes'])}")
    print(f"  collisions      {int(summary['collisions'])}")
    print(f"  speed           {summary['steps_per_s']:.0f} steps/s")
