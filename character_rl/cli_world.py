"""The command line's world commands: ``scenario`` (netconvert a ring or a roundabout), ``demo`` (the whole
pipeline on a shipped scenario) and ``render`` (a top-down animation). A part of cli.py, which alone calls it, kept
in a file of its own to keep that one short; like cli.py it only parses and prints."""

from __future__ import annotations

import argparse
from pathlib import Path

from character_rl.cli import count_arg, integer_at_least, options_given, seed_arg


def add_world_commands(sub: argparse._SubParsersAction) -> None:
    """The ``scenario``, ``demo`` and ``render`` subcommands."""
    _add_scenario(sub)
    _add_demo(sub)
    _add_render(sub)


def _scenario_ring(args: argparse.Namespace) -> int:
    from character_rl.scenario.ring import RingSpec, build_ring

    spec = RingSpec(lanes=args.lanes, length_m=args.length, speed_limit_mps=args.speed_limit,
                    vehicles=args.vehicles, seed=args.seed)
    out = build_ring(spec, args.out)
    print(f"ring scenario written to {out}")
    return 0


def _scenario_roundabout(args: argparse.Namespace) -> int:
    from character_rl.scenario.roundabout import RoundaboutSpec, build_roundabout

    spec = RoundaboutSpec(lanes=args.lanes, radius_m=args.radius, arms=args.arms, arm_length_m=args.arm_length,
                          arm_lanes=args.arm_lanes, demand_vph=args.demand, flow_tau_s=args.flow_tau,
                          flow_min_gap_m=args.flow_min_gap, seed=args.seed)
    out = build_roundabout(spec, args.out)
    print(f"roundabout scenario written to {out}")
    return 0


def _demo(args: argparse.Namespace) -> int:
    from character_rl.demo import run_demo

    run_demo(out=Path(args.out), scenario=args.scenario, **options_given(args, "seed", "steps"))
    return 0


def _add_scenario(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("scenario", help="generate a SUMO scenario with netconvert")
    kinds = p.add_subparsers(dest="kind", required=True)
    ring = kinds.add_parser("ring", help="the paper's closed multi-lane ring")
    ring.add_argument("--lanes", type=int, default=3, help="lanes, 1..6 (default 3)")
    ring.add_argument("--length", type=float, default=300.0, help="circumference in m (default 300)")
    ring.add_argument("--vehicles", type=count_arg, default=21, help="vehicles in the shipped population (default 21)")
    ring.add_argument("--speed-limit", type=float, default=10.0, help="m/s (default 10)")
    ring.add_argument("--seed", type=seed_arg, default=0, help="seed of the shipped placement (default 0)")
    ring.add_argument("--out", required=True, help="output folder")
    ring.set_defaults(func=_scenario_ring)
    rb = kinds.add_parser("roundabout", help="a true roundabout with approach arms and SUMO flows")
    # The ranges named here are RoundaboutSpec's, which checks them (one error naming the field, before any file).
    rb.add_argument("--lanes", type=int, default=2, help="lanes on the ring, 1..6 (default 2)")
    rb.add_argument("--radius", type=float, default=30.0,
                    help="ring radius in m, at least 6.4 m per ring lane (default 30)")
    rb.add_argument("--arms", type=int, default=4,
                    help="approach arms, 0..8; learning agents' trips need at least 2 (default 4)")
    rb.add_argument("--arm-length", type=float, default=150.0, help="length of each arm in m, > 0 (default 150)")
    rb.add_argument("--arm-lanes", type=int, default=1,
                    help="lanes of each arm's entry and exit road, 1..--lanes (default 1)")
    rb.add_argument("--demand", type=float, default=300.0,
                    help="vehicles/hour entering per arm, 0..3600 per arm lane (default 300)")
    rb.add_argument("--flow-tau", type=float, default=1.0,
                    help="the flows' desired time headway (SUMO's tau) in s, > 0 (default 1)")
    rb.add_argument("--flow-min-gap", type=float, default=2.5,
                    help="the flows' standstill gap (SUMO's minGap) in m, >= 0 (default 2.5)")
    rb.add_argument("--seed", type=seed_arg, default=0,
                    help="SUMO's random seed in the .sumocfg: the flows' random departures, 0..2147483647 (default 0)")
    rb.add_argument("--out", required=True, help="output folder")
    rb.set_defaults(func=_scenario_roundabout)


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the pipeline on a shipped default scenario")
    p.add_argument("--scenario", default=None,
                   help="'ring' (default) or 'roundabout', the shipped ones with their policies, or a scenario folder "
                        "(driven by its world's shipped policy)")
    p.add_argument("--out", default="runs/demo", help="output folder (default runs/demo)")
    p.add_argument("--seed", type=seed_arg, default=None, help="seed of placement and characters (default 0)")
    p.add_argument("--steps", type=count_arg, default=None, help="steps of 0.1 s (default 3000)")
    p.set_defaults(func=_demo)


def _render(args: argparse.Namespace) -> int:
    from character_rl.analysis.render import RenderConfig, run_render

    config = RenderConfig(trajectories=args.trajectories, out=args.out,
                          **options_given(args, "net", "characters", "episode", "start", "steps", "every", "fps"))
    print(f"animation written to {run_render(config)}")
    return 0


def _add_render(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("render", help="a top-down animation of a trajectory or FCD file, every vehicle coloured by "
                                      "its character (GIF; MP4 where ffmpeg is installed)")
    # Options left out (default None) take RenderConfig's defaults, which the help texts name (tests/test_render.py).
    p.add_argument("--trajectories", required=True, help="trajectory file (.parquet/.csv) or SUMO FCD output (.xml, "
                                                         ".xml.gz)")
    p.add_argument("--net", default=None, help="the .net.xml whose lanes are drawn (default: a table's own scenario, "
                                               "from its metadata; FCD input without it is drawn without lanes)")
    p.add_argument("--characters", default=None,
                   help="an infer CSV (vehicle_id, c1, c2, c3): colour by these estimates (default: the true "
                        "characters of the table; SUMO's cars have none)")
    p.add_argument("--episode", type=integer_at_least(0), default=None, help="episode to draw (default: the first)")
    p.add_argument("--start", type=integer_at_least(0), default=None, help="first step to draw (default 0)")
    p.add_argument("--steps", type=count_arg, default=None, help="steps from --start (default: to the episode's end)")
    p.add_argument("--every", type=count_arg, default=None,
                   help="draw every K-th step (default: at most 300 frames, every 10th step of a 3000-step episode)")
    p.add_argument("--fps", type=count_arg, default=None, help="frames per second of the animation (default 10)")
    p.add_argument("--out", required=True, help="animation file, .gif (or .mp4, with ffmpeg)")
    p.set_defaults(func=_render)
