"""Steps per second of the env against raw libsumo doing the same SUMO work, and their ratio (goal: >= 0.5).

Env: ``RoundaboutParallelEnv()``, the default scenario (21 learning agents on the shipped 3-lane ring, the
safety layer on), every agent acting uniformly at random in [-1, 1]^2. Only ``env.step`` is timed (drawing
the random actions and building their dict is not); the info dicts are not read.

Raw: the same SUMO session reloaded with the same seed through ``RingTraffic.reset``, so the same 21 cars
are inserted at the same places with the same speed modes and lane-change modes (and no subscriptions:
on libsumo the env reads the states by direct queries, ``SumoSession.poll_vehicles``). Then each
step replays exactly the commands the env sent in that step, straight through libsumo's compiled functions
(those the env itself calls, without libsumo's Python wrappers): ``vehicle.setSpeed`` for each of the 21 agents
with the speed the env commanded, ``vehicle.changeLane`` for each lane change the safety layer approved, then
``simulationStep()``. Nothing is read back (reading the states is the env's
work). The commands are recorded in an untimed env run of the same seed just before the timed one: SUMO
is deterministic, so the recorded run, the timed run and the replay drive the very same trajectories; the
script checks that all three end in the same vehicle states.

Wall-clock rates, and the same ratio in CPU time of this thread (which a busy machine's scheduler
disturbs less: time spent waiting for a core is not counted). The speed of a shared machine drifts by up
to 2x within seconds, so short env and raw runs alternate ``--repeats`` times; each env run is compared
with the raw run right after it, and the medians are reported. Before the runs, one reset and one step
are timed apart: the compiled kernels of ``character_rl.env.kernel`` are loaded from numba's cache there,
or compiled on the first run after an install or an edit of that file.
It ends with the verdict on the goal (met / NOT met). Run: .venv/bin/python benchmarks/env_step.py [--steps 1000]
[--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import dataclass, field

import numpy as np

from character_rl.cli import Parser, count_arg
from character_rl.env import RoundaboutParallelEnv
from character_rl.sim.session import SumoSession, VehicleStates

GOAL_RATIO = 0.5  # the env at least half as fast as raw libsumo on the same SUMO work


@dataclass
class CommandLog:
    """The speed (m/s) and lane-change commands a SumoSession sent, one entry per step."""

    speeds: list[tuple[list[str], list[float]]] = field(default_factory=list)
    lane_changes: list[tuple[list[str], list[int]]] = field(default_factory=list)

    def attach(self, sim: SumoSession) -> None:
        """Record every ``drive`` of ``sim`` (still sending it on)."""
        drive = sim.drive

        def record(ids: list[str], speed_mps: np.ndarray, lane_index: np.ndarray) -> None:
            lanes = np.asarray(lane_index).tolist()
            self.speeds.append((list(ids), np.asarray(speed_mps, dtype=np.float64).tolist()))
            self.lane_changes.append(([v for v, k in zip(ids, lanes, strict=True) if k >= 0],
                                      [k for k in lanes if k >= 0]))
            drive(ids, speed_mps, lane_index)

        sim.drive = record  # type: ignore[method-assign]

    @staticmethod
    def detach(sim: SumoSession) -> None:
        """Stop recording: ``sim`` uses its own method again."""
        del sim.drive


@dataclass
class Seconds:
    """Time spent in the measured code: wall clock and this thread's CPU time (s)."""

    wall: float = 0.0
    cpu: float = 0.0


def random_actions(env: RoundaboutParallelEnv, rng: np.random.Generator) -> dict[str, np.ndarray]:
    return dict(zip(env.agents, rng.uniform(-1.0, 1.0, (len(env.agents), 2)).astype(np.float32), strict=True))


def first_calls(env: RoundaboutParallelEnv) -> float:
    """Seconds of the first reset and step of a fresh env (numba's cache load or compile included)."""
    start = time.perf_counter()
    env.reset(seed=0)
    env.step(random_actions(env, np.random.default_rng(0)))
    return time.perf_counter() - start


def run_env(env: RoundaboutParallelEnv, steps: int, seed: int, log: CommandLog | None = None
            ) -> tuple[Seconds, VehicleStates]:
    """Time inside ``env.step`` over ``steps`` random steps; the final vehicle states. Given a ``log``, the
    commands sent go into it (the recording then counts in the time)."""
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    if log is not None:
        log.attach(env.core.sim)
    elapsed = Seconds()
    try:
        for _ in range(steps):
            actions = random_actions(env, rng)
            wall, cpu = time.perf_counter(), time.thread_time()
            env.step(actions)
            elapsed.cpu += time.thread_time() - cpu
            elapsed.wall += time.perf_counter() - wall
    finally:
        if log is not None:
            CommandLog.detach(env.core.sim)
    return elapsed, env.core.sim.poll_vehicles()


def run_raw(env: RoundaboutParallelEnv, log: CommandLog) -> tuple[Seconds, VehicleStates]:
    """Time of replaying ``log`` through libsumo on the episode the env just ran; the final vehicle states."""
    core = env.core
    core.reset(core.sim.seed, core.characters, core.v_target)
    # the one place outside sim/ that calls SUMO itself: this is the raw-libsumo yardstick, through the compiled
    # functions the env's session calls too (sim/session.py)
    import libsumo._libsumo as compiled

    set_speed, change_lane, simulation_step = (compiled.vehicle_setSpeed, compiled.vehicle_changeLane,
                                               compiled.simulation_step)
    duration_s = core.sim.step_length_s
    wall, cpu = time.perf_counter(), time.thread_time()
    for (ids, speeds), (movers, lanes) in zip(log.speeds, log.lane_changes, strict=True):
        for vid, v in zip(ids, speeds, strict=True):
            set_speed(vid, v)
        for vid, lane in zip(movers, lanes, strict=True):
            change_lane(vid, lane, duration_s)
        simulation_step()
    elapsed = Seconds(cpu=time.thread_time() - cpu, wall=time.perf_counter() - wall)
    return elapsed, core.sim.poll_vehicles()


def same_states(a: VehicleStates, b: VehicleStates) -> bool:
    return (a.ids == b.ids and a.edge == b.edge and np.array_equal(a.lane_position_m, b.lane_position_m)
            and np.array_equal(a.lane_index, b.lane_index) and np.array_equal(a.speed_mps, b.speed_mps))


def main() -> None:
    parser = Parser(prog="env_step.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=count_arg, default=1000, help="steps per run, at most one episode (3000)")
    parser.add_argument("--repeats", type=count_arg, default=5, help="alternating env / raw runs")
    args = parser.parse_args()
    env = RoundaboutParallelEnv()
    if args.steps > env.config.episode_steps:
        env.close()
        parser.error(f"--steps: must be in [1, {env.config.episode_steps}], got {args.steps}")
    env_runs, raw_runs, identical = [], [], True
    try:
        first_s = first_calls(env)
        for seed in range(args.repeats):
            log = CommandLog()
            _, logged_final = run_env(env, args.steps, seed, log)
            env_s, env_final = run_env(env, args.steps, seed)
            raw_s, raw_final = run_raw(env, log)
            env_runs.append(env_s)
            raw_runs.append(raw_s)
            identical &= same_states(env_final, logged_final) and same_states(env_final, raw_final)
            print(f"run {seed}: env {args.steps / env_s.wall:6.0f} steps/s   raw {args.steps / raw_s.wall:6.0f} steps/s"
                  f"   ratio {raw_s.wall / env_s.wall:.2f}   (CPU time: {raw_s.cpu / env_s.cpu:.2f})")
    finally:
        env.close()
    ratio = statistics.median(r.wall / e.wall for e, r in zip(env_runs, raw_runs, strict=True))
    cpu_ratio = statistics.median(r.cpu / e.cpu for e, r in zip(env_runs, raw_runs, strict=True))
    env_us = statistics.median(1e6 * e.wall / args.steps for e in env_runs)
    raw_us = statistics.median(1e6 * r.wall / args.steps for r in raw_runs)
    print(f"first reset + step (kernels loaded or compiled): {first_s:.2f} s")
    print(f"env  RoundaboutParallelEnv(), {len(env.possible_agents)} agents  {1e6 / env_us:7.0f} steps/s  "
          f"({env_us:5.0f} us/step)")
    print(f"raw  libsumo, the same commands         {1e6 / raw_us:7.0f} steps/s  ({raw_us:5.0f} us/step)")
    print(f"ratio env / raw (median of the runs)    {ratio:7.2f}")
    print(f"ratio in CPU time (median of the runs)  {cpu_ratio:7.2f}")
    print(f"raw replay reproduced the env's final states: {'yes' if identical else 'NO'}")
    if not identical:  # the two sides did different SUMO work: no ratio to judge
        verdict = "NOT judged (the replay did other work than the env)"
    else:
        verdict = "met" if ratio >= GOAL_RATIO else "NOT met"
    print(f"goal: env / raw >= {GOAL_RATIO:g} (median wall-time ratio): {verdict}")


if __name__ == "__main__":
    main()
