"""Figure 7 as a reward ablation (issue 31, SPEC §9): train the three axis policies, sweep each on its own axis.

Trains ``runners/configs/figure7/c1.toml``, ``c2.toml`` and ``c3.toml`` over the quick preset into ``DIR/c1`` ..
``DIR/c3`` (a run already complete is kept, an interrupted one resumes), or takes ``--policies P1 P2 P3``; then
sweeps each along its own axis (7 values, ``--seeds`` seeds, its training scenario and traffic) beside the shipped
multi-character policy's axis sweep (or ``--multi``), and writes ``figure7_runs.csv``, ``figure7_trends.csv`` and
``figure7.png`` into ``DIR`` (:func:`character_rl.analysis.figure7.run_figure7`; its sweeps resume too). Each
training is about as long as the quick preset's (12-50 min on 2 cores).

Run: .venv/bin/python runners/figure7.py --out runs/figure7 [--policies P1 P2 P3] [--multi P] [--seeds 10]
     [--train-seed 0]
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from character_rl.analysis.figure7 import FIGURE7_CONFIG, run_figure7
from character_rl.cli import Parser, count_arg, seed_arg
from character_rl.rl.policy import Policy
from character_rl.rl.policy_env import load_policy
from character_rl.rl.train import run_train, train_config

CONFIGS = Path(__file__).resolve().parent / "configs" / "figure7"


def train_axis_policies(out: Path, seed: int) -> list[Path]:
    """Train (or resume, or keep) the three axis presets' runs in ``out/c1`` .. ``out/c3``; their policy files."""
    policies = []
    for k in (1, 2, 3):
        run, config_file = out / f"c{k}", str(CONFIGS / f"c{k}.toml")
        resume = (run / "checkpoint.pt").exists()
        config = train_config("quick", config_file, run, resume, seed=seed)
        command = f"character-rl train --preset quick --config runners/configs/figure7/c{k}.toml --out {run}"
        outcome = run_train(config, run, resume=resume, command=command + f" --seed {seed}", config_file=config_file)
        if not outcome.finished:
            raise SystemExit(f"training c{k} stopped before its end; run the same command again to resume")
        policies.append(run / "policy.pt")
    return policies


def main(argv: Sequence[str] | None = None) -> None:
    """Train if needed, sweep, print the trends; bad input is one line ``error: ...`` and exit code 2."""
    parser = Parser(prog=Path(__file__).name, description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, type=Path, help="output folder (runs c1..c3 and the figure)")
    parser.add_argument("--policies", nargs=3, default=None, metavar=("P1", "P2", "P3"),
                        help="axis policies to sweep instead of training them")
    parser.add_argument("--multi", default=None, help="the multi-character policy (default: the shipped one)")
    parser.add_argument("--seeds", type=count_arg, default=len(FIGURE7_CONFIG.seeds),
                        help=f"seeds per value (default {len(FIGURE7_CONFIG.seeds)})")
    parser.add_argument("--train-seed", type=seed_arg, default=0, help="the trainings' seed (default 0)")
    args = parser.parse_args(argv)
    try:
        config = replace(FIGURE7_CONFIG, seeds=tuple(range(args.seeds)))
        given = [Policy.load(p) for p in args.policies] if args.policies else None
        multi = load_policy(args.multi)
        axis = given or [Policy.load(p) for p in train_axis_policies(args.out, args.train_seed)]
        result = run_figure7(axis, multi, args.out, config)
    except (ValueError, FileNotFoundError) as exc:
        parser.error(str(exc))
    print(result.text)
    print("wrote " + ", ".join(str(p) for p in result.files.values()))


if __name__ == "__main__":
    main()
