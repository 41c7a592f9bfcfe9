"""The front door: ``character-rl SUBCOMMAND``. Only this module parses arguments."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from character_rl.paths import DEFAULT_SCENARIO

Handler = Callable[[argparse.Namespace], int]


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
                          demand_vph=args.demand, seed=args.seed)
    out = build_roundabout(spec, args.out)
    print(f"roundabout scenario written to {out}")
    return 0


def _demo(args: argparse.Namespace) -> int:
    from character_rl.demo import run_demo

    run_demo(scenario=Path(args.scenario), out=Path(args.out), seed=args.seed, steps=args.steps)
    return 0


def _train(args: argparse.Namespace) -> int:
    from character_rl.config import load_config
    from character_rl.rl.train import Trainer, TrainConfig

    config = load_config(TrainConfig, preset=args.preset, file=args.config)
    overrides = {k: v for k, v in (("seed", args.seed), ("workers", args.workers)) if v is not None}
    if overrides:
        from dataclasses import replace

        config = replace(config, **overrides)
    trainer = Trainer(config, args.out, resume=args.resume)
    try:
        trainer.run()
    finally:
        trainer.close()
    print(f"run folder: {args.out}")
    return 0


def _add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the multi-character TD3 policy against SUMO traffic")
    p.add_argument("--preset", default="quick", help="quick (default, ~30 min on 2 cores) or paper")
    p.add_argument("--config", default=None, help="a TOML file overriding the preset key by key")
    p.add_argument("--out", required=True, help="run folder, e.g. runs/quick")
    p.add_argument("--seed", type=int, default=None, help="overrides the config's seed")
    p.add_argument("--workers", type=int, default=None, help="SUMO worker processes (0 = in-process)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.set_defaults(func=_train)


def _add_scenario(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("scenario", help="generate a SUMO scenario with netconvert")
    kinds = p.add_subparsers(dest="kind", required=True)
    ring = kinds.add_parser("ring", help="the paper's closed multi-lane ring")
    ring.add_argument("--lanes", type=int, default=3, help="lanes, 1..6 (default 3)")
    ring.add_argument("--length", type=float, default=300.0, help="circumference in m (default 300)")
    ring.add_argument("--vehicles", type=int, default=21, help="vehicles in the shipped population (default 21)")
    ring.add_argument("--speed-limit", type=float, default=10.0, help="m/s (default 10)")
    ring.add_argument("--seed", type=int, default=0, help="seed of the shipped placement (default 0)")
    ring.add_argument("--out", required=True, help="output folder")
    ring.set_defaults(func=_scenario_ring)
    rb = kinds.add_parser("roundabout", help="a true roundabout with approach arms and SUMO flows")
    rb.add_argument("--lanes", type=int, default=2, help="lanes on the ring, 1..6 (default 2)")
    rb.add_argument("--radius", type=float, default=30.0, help="ring radius in m (default 30)")
    rb.add_argument("--arms", type=int, default=4, help="approach arms, 0..8 (default 4)")
    rb.add_argument("--arm-length", type=float, default=150.0, help="m (default 150)")
    rb.add_argument("--demand", type=float, default=300.0, help="vehicles/hour entering per arm (default 300)")
    rb.add_argument("--seed", type=int, default=0)
    rb.add_argument("--out", required=True, help="output folder")
    rb.set_defaults(func=_scenario_roundabout)


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the pipeline on the shipped default scenario")
    p.add_argument("--scenario", default=str(DEFAULT_SCENARIO), help="scenario folder")
    p.add_argument("--out", default="runs/demo", help="output folder (default runs/demo)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=3000, help="steps of 0.1 s (default 3000)")
    p.set_defaults(func=_demo)


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser."""
    parser = argparse.ArgumentParser(prog="character-rl", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    _add_scenario(sub)
    _add_demo(sub)
    _add_train(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one subcommand; bad input prints one line ``error: ...`` and returns 2."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
