"""Steps per second of the env against raw libsumo doing the same SUMO work, and their ratio (goal: >= 0.5 on
the ring, >= 0.4 on the roundabout).

Env, ``--scenario ring`` (the default): ``RoundaboutParallelEnv()``, the default scenario (21 learning agents on
the shipped 3-lane ring, the safety layer on). ``--scenario roundabout``: 12 learning agents making trips on a
2-lane, 4-arm roundabout with SUMO flows of 300 veh/h per arm (``character-rl scenario roundabout --lanes 2
--arms 4``, built in a temporary folder), its default sensing range (the circulating ring's circumference), the
lane-graph neighbour search. Every agent acts uniformly at random in [-1, 1]^2. Only ``env.step`` is timed
(drawing the random actions and building their dict is not); the info dicts are not read.

Raw: the same SUMO session reloaded with the same seed through the engine's ``reset``, so the same cars are
inserted at the same places with the same speed modes and lane-change modes (and no subscriptions: on
libsumo the env reads the states by direct queries, ``SumoSession.poll_vehicles``). Then each step replays
exactly the commands the env sent in that step, straight through libsumo's compiled functions (those the env
itself calls, without libsumo's Python wrappers): ``vehicle.setSpeed`` for each agent with the speed the env
commanded, ``vehicle.changeLane`` for each lane change the safety layer approved, then ``simulationStep()``;
then, after the step, the trips' ends and starts the env made (``SumoSession.remove_vehicle``, ``add_route``,
``add_vehicle``, ``control``, the env's own calls). On the ring nothing is read back (reading the states is the
env's work). On the roundabout the yardstick also reads, after each step, what the env must read to drive
there: the vehicle list, each vehicle's lane, lane position and speed, and a new vehicle's length and route,
one plain query each; the part of its time spent reading is printed. The commands are recorded in an untimed
env run of the same seed just before the timed one: SUMO is deterministic, so the recorded run, the timed run
and the replay drive the very same trajectories; the script checks that all three end in the same vehicle
states.

Wall-clock rates, and the same ratio in CPU time of this thread (which a busy machine's scheduler
disturbs less: time spent waiting for a core is not counted). The speed of a shared machine drifts by up
to 2x within seconds, so short env and raw runs alternate ``--repeats`` times; each env run is compared
with the raw run right after it, and the medians are reported. Before the runs, one reset and one step
are timed apart: the compiled kernels of ``character_rl.env.kernel`` (and, on the roundabout,
``character_rl.env.neighbours_kernel``) are loaded from numba's cache there, or compiled on the first run after
an install or an edit of those files.
It ends with the verdict on the goal (met / NOT met).

``--backend subprocess`` measures instead what running the env's engine in a child process costs: the same env
with ``backend="subprocess"`` against ``backend="libsumo"`` in this process, the same seeds and random actions,
the two taking turns step by step (so that a shared machine's drifting speed hits both alike), ``--repeats`` runs,
``env.step`` timed alone; it prints the median per-step times, the median ratio subprocess / in-process (goal: at
most 1.5), the same ratio in CPU time (this thread's and the child process's, which waiting for a busy machine's
cores does not count: the work added) and whether the two gave the same observations at every step.
Run: .venv/bin/python benchmarks/env_step.py [--scenario ring|roundabout] [--backend libsumo|subprocess]
[--steps 1000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from character_rl.cli import Parser, count_arg
from character_rl.env import EnvConfig, RoundaboutParallelEnv
from character_rl.scenario.roundabout import RoundaboutSpec, build_roundabout
from character_rl.sim.session import SumoSession

GOAL_RATIO = {"ring": 0.5, "roundabout": 0.4}  # the env at least this fast relative to raw libsumo's same work
GOAL_SUBPROCESS_RATIO = 1.5  # a subprocess env's step at most this many times the in-process env's
ROUNDABOUT = RoundaboutSpec(lanes=2, arms=4, demand_vph=300.0)  # character-rl scenario roundabout --lanes 2 --arms 4
ROUNDABOUT_AGENTS = 12
TRIP_CALLS = ("remove_vehicle", "add_route", "add_vehicle", "control")  # a trip's end and start, after a step
FinalStates = tuple[tuple[str, ...], tuple[str, ...], tuple[float, ...], tuple[float, ...]]


@dataclass
class CommandLog:
    """The speed (m/s) and lane-change commands a SumoSession sent, one entry per step, and the trip calls
    (:data:`TRIP_CALLS`) made after each step: (steps driven before it, method, arguments)."""

    speeds: list[tuple[list[str], list[float]]] = field(default_factory=list)
    lane_changes: list[tuple[list[str], list[int]]] = field(default_factory=list)
    trips: list[tuple[int, str, tuple[Any, ...], dict[str, Any]]] = field(default_factory=list)

    def attach(self, sim: SumoSession) -> None:
        """Record every ``drive`` and trip call of ``sim`` (still sending them on)."""
        drive = sim.drive

        def record(ids: Sequence[str], speed_mps: np.ndarray, lane_index: np.ndarray) -> None:
            lanes = np.asarray(lane_index).tolist()
            self.speeds.append((list(ids), np.asarray(speed_mps, dtype=np.float64).tolist()))
            self.lane_changes.append(([v for v, k in zip(ids, lanes, strict=True) if k >= 0],
                                      [k for k in lanes if k >= 0]))
            drive(ids, speed_mps, lane_index)

        sim.drive = record  # type: ignore[method-assign]
        for name in TRIP_CALLS:
            setattr(sim, name, self._recorder(name, getattr(sim, name)))

    def _recorder(self, name: str, call: Any) -> Any:
        def record(*args: Any, **kwargs: Any) -> Any:
            self.trips.append((len(self.speeds), name, args, kwargs))
            return call(*args, **kwargs)
        return record

    @staticmethod
    def detach(sim: SumoSession) -> None:
        """Stop recording: ``sim`` uses its own methods again."""
        for name in ("drive", *TRIP_CALLS):
            delattr(sim, name)


@dataclass
class Seconds:
    """Time spent in the measured code: wall clock and this thread's CPU time (s); ``reading``: the wall-clock
    part of it spent reading the vehicles (the roundabout's raw replay)."""

    wall: float = 0.0
    cpu: float = 0.0
    reading: float = 0.0


def random_actions(env: RoundaboutParallelEnv, rng: np.random.Generator) -> dict[str, np.ndarray]:
    return dict(zip(env.agents, rng.uniform(-1.0, 1.0, (len(env.agents), 2)).astype(np.float32), strict=True))


def first_calls(env: RoundaboutParallelEnv) -> float:
    """Seconds of the first reset and step of a fresh env (numba's cache load or compile included)."""
    start = time.perf_counter()
    env.reset(seed=0)
    env.step(random_actions(env, np.random.default_rng(0)))
    return time.perf_counter() - start


def final_states() -> FinalStates:
    """Every vehicle in the running libsumo simulation, ids sorted: ids, lane ids, lane positions (m), speeds
    (m/s), read straight from SUMO (the session's cached vehicle list does not see the raw replay's steps)."""
    import libsumo

    v = libsumo.vehicle
    ids = tuple(sorted(v.getIDList()))
    return (ids, tuple(map(v.getLaneID, ids)), tuple(map(v.getLanePosition, ids)), tuple(map(v.getSpeed, ids)))


def run_env(env: RoundaboutParallelEnv, steps: int, seed: int, log: CommandLog | None = None
            ) -> tuple[Seconds, FinalStates]:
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
    return elapsed, final_states()


def run_raw(env: RoundaboutParallelEnv, log: CommandLog, read: bool) -> tuple[Seconds, FinalStates]:
    """Time of replaying ``log`` through libsumo on the episode the env just ran, reading the vehicles after
    each step when ``read``; the final vehicle states."""
    core = env.core
    core.reset(core.sim.seed, core.characters, core.v_target)
    # the one place outside sim/ that calls SUMO itself: this is the raw-libsumo yardstick, through the compiled
    # functions the env's session calls too (sim/session.py)
    import libsumo._libsumo as compiled

    set_speed, change_lane, simulation_step = (compiled.vehicle_setSpeed, compiled.vehicle_changeLane,
                                               compiled.simulation_step)
    id_list, lane_id, lane_position, speed, vehicle_length, route = (
        compiled.vehicle_getIDList, compiled.vehicle_getLaneID, compiled.vehicle_getLanePosition,
        compiled.vehicle_getSpeed, compiled.vehicle_getLength, compiled.vehicle_getRoute)
    duration_s, trips, seen = core.sim.step_length_s, iter(log.trips), set(core.sim.poll_vehicles().ids)
    trip = next(trips, None)
    elapsed = Seconds()
    wall, cpu = time.perf_counter(), time.thread_time()
    for step, ((ids, speeds), (movers, lanes)) in enumerate(zip(log.speeds, log.lane_changes, strict=True), 1):
        for vid, v in zip(ids, speeds, strict=True):
            set_speed(vid, v)
        for vid, lane in zip(movers, lanes, strict=True):
            change_lane(vid, lane, duration_s)
        simulation_step()
        if read:
            start = time.perf_counter()
            now = id_list()
            _states = [(lane_id(vid), lane_position(vid), speed(vid)) for vid in now]
            if [(vehicle_length(vid), route(vid)) for vid in now if vid not in seen]:  # the new vehicles'
                seen.update(now)
            elapsed.reading += time.perf_counter() - start
        while trip is not None and trip[0] == step:
            getattr(core.sim, trip[1])(*trip[2], **trip[3])
            trip = next(trips, None)
    elapsed.cpu, elapsed.wall = time.thread_time() - cpu, time.perf_counter() - wall
    return elapsed, final_states()


def same_states(a: FinalStates, b: FinalStates) -> bool:
    return a == b


def make_env(scenario: str, folder: Path, backend: str = "libsumo") -> RoundaboutParallelEnv:
    """The env of ``--scenario`` on ``backend``: the default ring, or 12 agents on the roundabout built into
    ``folder`` (once)."""
    if scenario == "ring":
        return RoundaboutParallelEnv(backend=backend)
    path = folder / "roundabout"
    if not path.exists():
        build_roundabout(ROUNDABOUT, path)
    return RoundaboutParallelEnv(EnvConfig(scenario=str(path), n_agents=ROUNDABOUT_AGENTS, backend=backend))


def child_cpu_s(env: RoundaboutParallelEnv) -> float:
    """CPU seconds the env's child process has used (Linux's /proc; NaN elsewhere or in-process)."""
    pid = getattr(env.core, "pid", None)
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return math.nan
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime, in clock ticks


def lockstep(envs: list[RoundaboutParallelEnv], steps: int, seed: int) -> tuple[list[Seconds], bool]:
    """Time inside each env's ``step`` over ``steps`` steps of the same random actions from ``reset(seed)``, the
    envs taking turns step by step (the first to go alternating), so that both see the same load of the machine:
    wall time, and CPU time of this thread plus the env's child process; and whether the envs gave the same
    observations at every step."""
    rng = np.random.default_rng(seed)
    for env in envs:
        env.reset(seed=seed)
    elapsed, identical = [Seconds() for _ in envs], True
    child_before = [child_cpu_s(env) for env in envs]
    for step in range(steps):
        actions = random_actions(envs[0], rng)
        out = []
        for i in np.roll(np.arange(len(envs)), step).tolist():
            wall, cpu = time.perf_counter(), time.thread_time()
            out.append(envs[i].step(actions)[0])
            elapsed[i].cpu += time.thread_time() - cpu
            elapsed[i].wall += time.perf_counter() - wall
        identical &= all(o.keys() == out[0].keys() and all(np.array_equal(o[a], out[0][a]) for a in o) for o in out)
    for env, seconds, before in zip(envs, elapsed, child_before, strict=True):
        if not math.isnan(before):
            seconds.cpu += child_cpu_s(env) - before
    return elapsed, identical


def subprocess_overhead(scenario: str, steps: int, repeats: int) -> None:
    """Print the step time of the subprocess backend against in-process libsumo, and the verdict on the goal."""
    with tempfile.TemporaryDirectory(prefix="env_step_") as folder:
        envs = [make_env(scenario, Path(folder), backend) for backend in ("libsumo", "subprocess")]
        try:
            first_s = [first_calls(env) for env in envs]
            runs, identical = [], True
            for seed in range(repeats):
                (here, child), same = lockstep(envs, steps, seed)
                runs.append((here, child))
                identical &= same
                print(f"run {seed}: in-process {1e6 * here.wall / steps:5.0f} us/step   subprocess "
                      f"{1e6 * child.wall / steps:5.0f} us/step   ratio {child.wall / here.wall:.2f}   (CPU time: "
                      f"{child.cpu / here.cpu:.2f})")
        finally:
            for env in envs:
                env.close()
    ratio = statistics.median(c.wall / h.wall for h, c in runs)
    cpu_ratio = statistics.median(c.cpu / h.cpu for h, c in runs)
    here_us, child_us = (statistics.median(1e6 * r[k].wall / steps for r in runs) for k in (0, 1))
    print(f"first reset + step: in-process {first_s[0]:.2f} s, subprocess {first_s[1]:.2f} s")
    agents = len(envs[0].possible_agents)
    print(f"env  {scenario}, {agents} agents, backend libsumo (in-process)  {here_us:5.0f} us/step")
    print(f"env  {scenario}, {agents} agents, backend subprocess            {child_us:5.0f} us/step  "
          f"(+{child_us - here_us:.0f} us)")
    print(f"ratio subprocess / in-process (median of the runs)  {ratio:5.2f}")
    print(f"ratio in CPU time, this thread and the child (median of the runs)  {cpu_ratio:5.2f}")
    print(f"the two gave the same observations at every step: {'yes' if identical else 'NO'}")
    verdict = "met" if ratio <= GOAL_SUBPROCESS_RATIO else "NOT met"
    print(f"goal: subprocess / in-process <= {GOAL_SUBPROCESS_RATIO:g} (median wall-time ratio): "
          f"{verdict if identical else 'NOT judged (the two did different work)'}")


def report(scenario: str, env: RoundaboutParallelEnv, steps: int, first_s: float, env_runs: list[Seconds],
           raw_runs: list[Seconds], identical: bool) -> None:
    """Print the medians of the runs and end with the verdict on the goal."""
    goal = GOAL_RATIO[scenario]
    ratio = statistics.median(r.wall / e.wall for e, r in zip(env_runs, raw_runs, strict=True))
    cpu_ratio = statistics.median(r.cpu / e.cpu for e, r in zip(env_runs, raw_runs, strict=True))
    env_us = statistics.median(1e6 * e.wall / steps for e in env_runs)
    raw_us = statistics.median(1e6 * r.wall / steps for r in raw_runs)
    print(f"first reset + step (kernels loaded or compiled): {first_s:.2f} s")
    if scenario == "ring":
        print(f"env  RoundaboutParallelEnv(), {len(env.possible_agents)} agents  {1e6 / env_us:7.0f} steps/s  "
              f"({env_us:5.0f} us/step)")
        print(f"raw  libsumo, the same commands         {1e6 / raw_us:7.0f} steps/s  ({raw_us:5.0f} us/step)")
    else:
        read_us = statistics.median(1e6 * r.reading / steps for r in raw_runs)
        print(f"env  roundabout, {len(env.possible_agents)} agents, range {env.core.sensing_range_m:.0f} m  "
              f"{1e6 / env_us:7.0f} steps/s  ({env_us:5.0f} us/step)")
        print(f"raw  libsumo, the same commands and reads {1e6 / raw_us:5.0f} steps/s  ({raw_us:5.0f} us/step, "
              f"{read_us:.0f} of them reading)")
    print(f"ratio env / raw (median of the runs)    {ratio:7.2f}")
    print(f"ratio in CPU time (median of the runs)  {cpu_ratio:7.2f}")
    print(f"raw replay reproduced the env's final states: {'yes' if identical else 'NO'}")
    if not identical:  # the two sides did different SUMO work: no ratio to judge
        verdict = "NOT judged (the replay did other work than the env)"
    else:
        verdict = "met" if ratio >= goal else "NOT met"
    print(f"goal: env / raw >= {goal:g} (median wall-time ratio): {verdict}")


def main() -> None:
    parser = Parser(prog="env_step.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", choices=tuple(GOAL_RATIO), default="ring",
                        help="the shipped ring (default) or the 2-lane, 4-arm roundabout with 12 agents")
    parser.add_argument("--steps", type=count_arg, default=1000, help="steps per run, at most one episode (3000)")
    parser.add_argument("--backend", choices=("libsumo", "subprocess"), default="libsumo",
                        help="libsumo (default): the env against raw libsumo; subprocess: the subprocess backend's "
                             "env step against the in-process env's")
    parser.add_argument("--repeats", type=count_arg, default=5, help="alternating env / raw runs")
    args = parser.parse_args()
    if args.steps > EnvConfig().episode_steps:
        parser.error(f"--steps: must be in [1, {EnvConfig().episode_steps}], got {args.steps}")
    if args.backend == "subprocess":
        subprocess_overhead(args.scenario, args.steps, args.repeats)
        return
    env_runs: list[Seconds] = []
    raw_runs: list[Seconds] = []
    identical = True
    with tempfile.TemporaryDirectory(prefix="env_step_") as folder:
        env = make_env(args.scenario, Path(folder))  # libsumo here: the raw replay drives its SUMO
        try:
            first_s = first_calls(env)
            for seed in range(args.repeats):
                log = CommandLog()
                _, logged_final = run_env(env, args.steps, seed, log)
                env_s, env_final = run_env(env, args.steps, seed)
                raw_s, raw_final = run_raw(env, log, read=args.scenario == "roundabout")
                env_runs.append(env_s)
                raw_runs.append(raw_s)
                identical &= same_states(env_final, logged_final) and same_states(env_final, raw_final)
                print(f"run {seed}: env {args.steps / env_s.wall:6.0f} steps/s   raw "
                      f"{args.steps / raw_s.wall:6.0f} steps/s   ratio {raw_s.wall / env_s.wall:.2f}   "
                      f"(CPU time: {raw_s.cpu / env_s.cpu:.2f})")
        finally:
            env.close()
    report(args.scenario, env, args.steps, first_s, env_runs, raw_runs, identical)


if __name__ == "__main__":
    main()
