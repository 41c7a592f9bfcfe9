"""Plain TD3 against character relabelling and the decomposed critic at equal wall time (SPEC §7).

Trains the quick preset with each variant of runners/configs/ablation/ (max_wall_minutes each), two at a time,
then measures the behaviour trends of every policy with a short sweep and prints a Markdown table.

Run: .venv/bin/python runners/ablation.py --out runs/ablation [--parallel 2] [--eval-steps 1000]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from character_rl.analysis.behaviour import BehaviourConfig, sweep, trends
from character_rl.pipeline import load_policy, policy_env_config

HERE = Path(__file__).resolve().parent
VARIANTS = ("plain", "relabel", "decomposed", "both")


def train(variant: str, out: Path) -> Path:
    run = out / variant
    if not (run / "policy.pt").exists():
        cmd = [sys.executable, "-m", "character_rl.cli", "train", "--preset", "quick", "--config",
               str(HERE / "configs" / "ablation" / f"{variant}.toml"), "--out", str(run)]
        if (run / "checkpoint.pt").exists():
            cmd.append("--resume")
        with (out / f"{variant}.log").open("w") as log:
            subprocess.run(cmd, check=True, stdout=log, stderr=subprocess.STDOUT)
    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="runs/ablation")
    parser.add_argument("--parallel", type=int, default=2)
    parser.add_argument("--eval-steps", type=int, default=1000)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS))
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with ThreadPoolExecutor(args.parallel) as pool:
        runs = list(pool.map(lambda v: train(v, out), args.variants))
    config = BehaviourConfig(values=(0.0, 0.5, 1.0, 1.5, 2.0), seeds=(0, 1), steps=args.eval_steps,
                             warmup_steps=min(300, args.eval_steps // 3))
    print("| variant | env steps | rho c1 (speed error) | rho c2 (follower gap) | rho c3 (lane changes) |")
    print("|---|---|---|---|---|")
    for variant, run in zip(args.variants, runs, strict=True):
        policy = load_policy(run / "policy.pt")
        table = trends(sweep(policy.act, policy_env_config(policy), config, progress=False))
        rho = [f"{r:+.2f}" for r in table["spearman_rho"]]
        print(f"| {variant} | {policy.metadata.get('env_steps', '?')} | {' | '.join(rho)} |")


if __name__ == "__main__":
    main()
