"""Plain TD3 against character relabelling and the decomposed critic at equal wall time (SPEC §7).

Trains the quick preset with each variant of runners/configs/ablation/ and each of ``--seeds``, **all runs at
once**, so that every run sees the same machine and the same share of it, for the variants' common
``max_wall_minutes``. Then it measures every policy two ways, with the toolkit's own commands:

- the Figure 7 sweep (``character-rl behaviour`` with its defaults: 7 values x 3 seeds x 3000 steps), whose
  Spearman rho per axis says whether the policy drives by its character the paper's way on the axes of C;
- inference accuracy on the policy's own rollouts (``character-rl accuracy --episodes 2 --noise 0 0.01``):
  how well the character can be read back from the driving, i.e. how much the behaviour depends on c at all.

Prints a Markdown table and writes it as ``OUT/ablation.csv``. Every step keeps its outputs, so the same
command run again after an interrupt goes on where it stopped (training with ``--resume``).

Run: .venv/bin/python runners/ablation.py --out runs/ablation [--seeds 0 1] [--parallel 2]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed, wait
from pathlib import Path

import pandas as pd
from tqdm import tqdm

from character_rl.atomic import write_csv
from character_rl.cli import Parser, count_arg, seed_arg
from character_rl.paths import output_folder
from character_rl.rl.policy import RUN_CHECKPOINT, RUN_POLICY

HERE = Path(__file__).resolve().parent
VARIANTS = ("plain", "relabel", "decomposed", "both")
ACCURACY_ARGS = ("--episodes", "2", "--noise-episodes", "2", "--noise", "0", "0.01")


def _cli(args: list[str], log: Path) -> None:
    """Run ``character-rl ARGS`` with its output appended to ``log`` (a resumed step adds to it); a failure names
    the log."""
    with log.open("a") as out:
        done = subprocess.run([sys.executable, "-m", "character_rl.cli", *args], stdout=out, stderr=subprocess.STDOUT)
    if done.returncode != 0:
        raise RuntimeError(f"character-rl {' '.join(args)} failed (exit {done.returncode}); see {log}")


def train(run: Path, variant: str, seed: int) -> None:
    """The quick preset with ``variant``'s config and ``seed`` into ``run`` (resumed if interrupted)."""
    if (run / RUN_POLICY).exists():
        return
    args = ["train", "--preset", "quick", "--config", str(HERE / "configs" / "ablation" / f"{variant}.toml"),
            "--seed", str(seed), "--out", str(run)]
    _cli(args + (["--resume"] if (run / RUN_CHECKPOINT).exists() else []), run.with_suffix(".train.log"))


def trained_steps(run: Path) -> int:
    """The env steps of the last episode in ``run``'s metrics.csv (0 before the first)."""
    try:
        last = pd.read_csv(run / "metrics.csv", usecols=["env_step"])["env_step"]
    except (FileNotFoundError, pd.errors.EmptyDataError, ValueError):
        return 0
    return int(last.iloc[-1]) if len(last) else 0


def evaluate(run: Path) -> dict[str, object]:
    """Behaviour trends and inference accuracy of the policy in ``run`` (each measured once, then read back)."""
    policy = str(run / RUN_POLICY)
    if not (run / "behaviour" / "behaviour_trends.csv").exists():
        _cli(["behaviour", "--policy", policy, "--out", str(run / "behaviour")], run.with_suffix(".behaviour.log"))
    if not (run / "accuracy" / "accuracy_table.csv").exists():
        _cli(["accuracy", "--policy", policy, *ACCURACY_ARGS, "--out", str(run / "accuracy")],
             run.with_suffix(".accuracy.log"))
    provenance = json.loads((run / "provenance.json").read_text())
    trends = pd.read_csv(run / "behaviour" / "behaviour_trends.csv")
    accuracy = pd.read_csv(run / "accuracy" / "accuracy_table.csv").set_index("noise_std")["accuracy_pct"]
    row: dict[str, object] = {
        "env_steps": provenance["env_steps"],
        "updates": provenance["n_updates"],
        "return_per_agent": provenance["final_metrics"]["return_per_agent"],
    }
    row.update({f"rho_c{int(r.component)}": r.spearman_rho for r in trends.itertuples()})
    row["trends_held"] = int(trends["holds"].sum())
    row.update({f"accuracy_pct_noise_{noise:g}": value for noise, value in accuracy.items()})
    return row


def main(argv: Sequence[str] | None = None) -> None:
    """Train, measure and tabulate every run; bad input is one line ``error: ...`` and exit code 2, before any
    training starts."""
    parser = Parser(prog=Path(__file__).name, description=__doc__,
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="runs/ablation", help="output folder (default runs/ablation)")
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    parser.add_argument("--seeds", nargs="+", type=seed_arg, default=[0, 1],
                        help="training seeds, integers >= 0 (default 0 1)")
    parser.add_argument("--parallel", type=count_arg, default=2, help="evaluations at once (default 2, one per core)")
    args = parser.parse_args(argv)
    if len(set(args.seeds)) < len(args.seeds):
        parser.error(f"--seeds: each seed once (two runs of one seed would share a folder), got {args.seeds}")
    try:
        ablate(output_folder(args.out, "--out"), args.variants, args.seeds, args.parallel)
    except (ValueError, OSError, RuntimeError) as exc:  # RuntimeError: a job that failed, its log named
        parser.error(str(exc))


def ablate(out: Path, variants: Sequence[str], seeds: Sequence[int], parallel: int) -> None:
    """Train every (variant, seed) at once into ``out``, measure the policies ``parallel`` at a time, write and
    print the table (module docstring)."""
    runs = {(v, s): out / f"{v}_seed{s}" for v in variants for s in seeds}
    print(f"training {len(runs)} runs at once (runners/configs/ablation/*.toml: max_wall_minutes each) ...", flush=True)
    with ThreadPoolExecutor(len(runs)) as pool, tqdm(desc="env steps trained, all runs", unit="step") as bar:
        training = [pool.submit(train, runs[key], *key) for key in runs]
        while wait(training, timeout=30).not_done:  # the runs' own progress is in their logs
            bar.update(sum(trained_steps(run) for run in runs.values()) - bar.n)
        for future in training:
            future.result()
    print("evaluating (character-rl behaviour, character-rl accuracy) ...", flush=True)
    with ThreadPoolExecutor(parallel) as pool:
        measured = {pool.submit(evaluate, run): key for key, run in runs.items()}
        done = {measured[f]: f.result() for f in tqdm(as_completed(measured), total=len(measured), unit="policy",
                                                        desc="policies measured")}
    rows = [done[key] for key in runs]
    table = pd.DataFrame(rows, index=pd.MultiIndex.from_tuples(list(runs), names=["variant", "seed"])).reset_index()
    write_csv(table, out / "ablation.csv")
    print(markdown(table))


def markdown(table: pd.DataFrame) -> str:
    """``table`` as a Markdown table, numbers to two decimals."""
    cells = [[f"{v:.2f}" if isinstance(v, float) else str(v) for v in row] for row in table.itertuples(index=False)]
    lines = ["| " + " | ".join(table.columns) + " |", "|" + "---|" * len(table.columns)]
    return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in cells])


if __name__ == "__main__":
    main()
