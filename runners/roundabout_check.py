"""The roundabout world's acceptance run: learning agents on trips among SUMO flows, with and without the safety layer.

Agents play uniformly random proto-actions (``--driver random``, the learner's warm-up; the agents crawl, as their
mean acceleration is 0), random ones with accelerations >= 0 (``forward``) or the shipped policy (``policy``) on a
roundabout scenario (default: ``character-rl scenario roundabout --lanes 2 --arms 4 --demand 300`` built in a
temporary folder) for ``--steps`` steps per seed. Per run it prints the agents' collisions, SUMO's teleports, the
trips started, ended at their exit, ended otherwise (a crash) and still running, the share of ended trips that
ended at their exit, the fewest agents on the road, SUMO's right-of-way and safe-speed braking and the refused
lane requests by rule.

Run: .venv/bin/python runners/roundabout_check.py [--scenario rb] [--agents 12] [--steps 3000] [--seeds 1]
     [--settings on off] [--driver random|forward|policy]
"""

from __future__ import annotations

import tempfile
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from character_rl.cli import Parser, count_arg
from character_rl.env.config import EnvConfig
from character_rl.env.network import LIMITED_BY, REFUSED_BY, NetworkTraffic
from character_rl.env.safety import SafetyConfig
from character_rl.scenario.roundabout import RoundaboutSpec, build_roundabout

SETTINGS = {"on": SafetyConfig(), "off": SafetyConfig(enabled=False)}


@dataclass
class TripCounts:
    """What the agents met in one run (sums over agent-steps, trips and steps)."""

    agent_steps: int = 0
    collisions: int = 0  # agents that crashed
    teleports: int = 0  # vehicles SUMO teleported (any vehicle)
    trips_started: int = 0
    trips_at_exit: int = 0
    trips_running: int = 0  # at the end of the run
    on_road_min: int = 1 << 30
    limited_by: Counter[str] = field(default_factory=Counter)
    refused_by: Counter[str] = field(default_factory=Counter)

    @property
    def trips_otherwise(self) -> int:
        """Trips that ended elsewhere than at their exit: their agent crashed."""
        return self.trips_started - self.trips_at_exit - self.trips_running

    @property
    def exit_share(self) -> float:
        ended = self.trips_at_exit + self.trips_otherwise
        return self.trips_at_exit / ended if ended else float("nan")


def drive(config: EnvConfig, steps: int, seed: int, act: Callable[[np.ndarray, np.random.Generator], np.ndarray]
          ) -> TripCounts:
    """``steps`` steps of ``act`` (policy inputs [n, 18], rng -> proto-actions [n, 2]) for every driving agent."""
    core = NetworkTraffic(config)
    rng = np.random.default_rng(seed)
    counts = TripCounts()
    try:
        core.reset(seed, config.character_space.sample(rng, config.n_agents), np.full(config.n_agents, 3.5))
        x = core.policy_inputs(core.observations()[1])
        for _ in range(steps):
            if not core.alive.any():
                break
            r = core.step(np.asarray(act(x, rng), dtype=np.float64))
            x = core.next_inputs(r)
            assert r.world is not None
            counts.agent_steps += len(r.reward)
            counts.collisions += r.n_crashed
            counts.teleports += core.sim.teleport_count()
            counts.on_road_min = min(counts.on_road_min, int(core.on_road.sum()))
            counts.limited_by.update(LIMITED_BY[k] for k in r.world["limited_by"].tolist() if k)
            counts.refused_by.update(REFUSED_BY[k] for k in r.world["refused_by"].tolist() if k)
        counts.trips_started, counts.trips_at_exit = core.trips_started, core.trips_ended
        counts.trips_running = core.trips_started - core.trips_ended - counts.collisions  # a crash ends its trip
        return counts
    finally:
        core.close()


def random_actions(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(-1.0, 1.0, size=(len(x), 2))


def forward_actions(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Random lane proto-actions, acceleration proto-actions uniform in [0, 1] (accelerations 0..a_max)."""
    return np.column_stack([rng.uniform(0.0, 1.0, len(x)), rng.uniform(-1.0, 1.0, len(x))])


def policy_actions() -> Callable[[np.ndarray, np.random.Generator], np.ndarray]:
    from character_rl.rl import Policy

    policy = Policy.default()
    return lambda x, rng: policy.act(x)


def main(argv: Sequence[str] | None = None) -> None:
    """Print the counts per setting; bad input is one line ``error: ...`` and exit code 2."""
    parser = Parser(prog=Path(__file__).name, description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", type=Path, help="a roundabout scenario folder (default: a 2-lane, 4-arm one, "
                        "300 veh/h per arm, built in a temporary folder)")
    parser.add_argument("--agents", type=count_arg, default=12, help="learning agents (default 12)")
    parser.add_argument("--steps", type=count_arg, default=3000, help="env steps per seed (default 3000)")
    parser.add_argument("--seeds", type=count_arg, default=1, help="seeds 0..N-1 (default 1)")
    parser.add_argument("--settings", nargs="+", choices=list(SETTINGS), default=list(SETTINGS),
                        help="safety layer on, off (default both)")
    parser.add_argument("--driver", choices=("random", "forward", "policy"), default="random",
                        help="uniformly random proto-actions (default), random ones with accelerations >= 0 "
                        "(forward: more trips end), or the shipped policy")
    parser.add_argument("--sensing-range", type=float, default=None, help="m (default: the ring's circumference)")
    parser.add_argument("--laps", type=int, default=0, help="extra circles per trip (default 0)")
    args = parser.parse_args(argv)
    act = {"random": random_actions, "forward": forward_actions}.get(args.driver) or policy_actions()
    with tempfile.TemporaryDirectory() as tmp:
        spec = RoundaboutSpec(lanes=2, arms=4, demand_vph=300.0)
        scenario = args.scenario or build_roundabout(spec, Path(tmp) / "rb")
        for name in args.settings:
            try:
                config = EnvConfig(scenario=str(scenario), n_agents=args.agents, safety=SETTINGS[name],
                                   sensing_range_m=args.sensing_range, laps=args.laps)
                runs = [drive(config, args.steps, seed, act) for seed in range(args.seeds)]
            except ValueError as exc:
                parser.error(str(exc))
            for seed, c in enumerate(runs):
                print(f"safety {name}, seed {seed}: {c.collisions} collisions, {c.teleports} teleports in "
                      f"{c.agent_steps:,} agent-steps; trips: {c.trips_started} started, {c.trips_at_exit} ended at "
                      f"their exit, {c.trips_otherwise} ended otherwise, {c.trips_running} running at the end "
                      f"(at their exit: {100 * c.exit_share:.1f} % of ended trips); agents on the road >= "
                      f"{c.on_road_min}; SUMO braked further: {dict(c.limited_by)}; lane requests refused by "
                      f"{dict(c.refused_by)}", flush=True)


if __name__ == "__main__":
    main()
