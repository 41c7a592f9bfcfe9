"""Steps per second of raw libsumo and of TraCI on the shipped default scenario (21 vehicles), and their ratio.

Both run the same work: load the scenario, step it, read every vehicle's state through subscriptions.
Run: .venv/bin/python benchmarks/sim_step.py [--steps 3000]
"""

from __future__ import annotations

import time

from character_rl.cli import Parser, count_arg
from character_rl.scenario import default_scenario
from character_rl.scenario.files import read_scenario
from character_rl.sim.session import SumoSession


def steps_per_second(backend: str, steps: int) -> float:
    """Steps per second of one backend on the default scenario, reading all vehicles every step."""
    scenario = default_scenario()
    files = read_scenario(scenario)["files"]
    routes = [scenario / files["routes"], scenario / files["vehicles"]]
    with SumoSession(scenario / files["net"], routes, backend=backend) as sim:
        sim.step()
        for vid in sim.poll_vehicles().ids:
            sim.subscribe(vid)
        start = time.perf_counter()
        for _ in range(steps):
            sim.step()
            sim.read_vehicles()
        return steps / (time.perf_counter() - start)


def main() -> None:
    parser = Parser(prog="sim_step.py", description=__doc__)
    parser.add_argument("--steps", type=count_arg, default=3000, help="steps per backend (default 3000)")
    args = parser.parse_args()
    fast = steps_per_second("libsumo", args.steps)
    slow = steps_per_second("traci", args.steps)
    print(f"libsumo  {fast:9.0f} steps/s")
    print(f"TraCI    {slow:9.0f} steps/s")
    print(f"ratio    {fast / slow:9.2f}x  (libsumo / TraCI)")


if __name__ == "__main__":
    main()
