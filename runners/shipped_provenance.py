"""Write the shipped policy's provenance.json from what is known of it, and say what is not.

The run folder of the shipped policy (its metrics.csv, config.json, checkpoint) is not kept; what is known is the
record in the policy file itself (its metadata: config, learner options, counts, versions, the command) and what the
file shows (the actor's sizes and a hash of its weights). The script writes that record, a ``policy_file`` block
computed from the file, and ``not_recorded``: what the record does not establish. ``tests/test_shipped_policy.py``
holds the written file to the policy file (the record, sizes, hash, the config against the counts).

Run: .venv/bin/python runners/shipped_provenance.py [--policy character_rl/assets/policy.pt] [--out FILE]
(default --out: provenance.json beside the policy file)
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from character_rl.cli import Parser
from character_rl.paths import DEFAULT_POLICY
from character_rl.rl.policy import Policy
from character_rl.rl.run_folder import atomic_write_text

NOT_RECORDED = [
    "git_commit: the commit the run started from is not established; fd7c088 is the record's (in it since e5cb84d, "
    "which shipped the policy; 6fe5ec9 calls it the HEAD at the end of training; issue 33 reads it as written by "
    "hand). 5099f1d, "
    "which changed the learner's rounding, was committed on 2026-12-16 at 13:27 UTC, within the 47.8 min before "
    "the policy was committed (e5cb84d, 14:20 UTC), and docs/notebook.md's bisect of reruns on another CPU puts a "
    "change of their weights at 5099f1d: which code the run ran is not known",
    "cpu_capability: not recorded (the field came later); on an AVX2 machine fd7c088 and this command gave other "
    "weights (docs/notebook.md)",
    "the run folder (metrics.csv, config.json, checkpoints) is not kept: final_metrics, wall_s and trained_on "
    "are the record's and cannot be checked against it",
]


def actor_sha256(policy: Policy) -> str:
    """SHA-256 of the actor's weights: the bytes of its one flat float32 tensor."""
    return hashlib.sha256(policy.actor.mlp.flat.detach().contiguous().numpy().tobytes()).hexdigest()


def policy_file_facts(policy: Policy, path: Path) -> dict[str, Any]:
    """What the policy file itself shows: the actor's hidden widths, parameter count, weights hash, C, file size."""
    return {
        "file": path.name,
        "bytes": path.stat().st_size,
        "hidden": list(policy.actor.hidden),
        "parameters": int(policy.actor.mlp.flat.numel()),
        "actor_sha256": actor_sha256(policy),
        "character_space": {"low": list(policy.character_space.low), "high": list(policy.character_space.high)},
    }


def provenance(path: Path) -> dict[str, Any]:
    """The provenance record of the policy file at ``path``: its metadata, ``policy_file`` and ``not_recorded``."""
    policy = Policy.load(path)
    return {**policy.metadata, "policy_file": policy_file_facts(policy, path), "not_recorded": NOT_RECORDED}


def main(argv: Sequence[str] | None = None) -> None:
    """Write the record; bad input is one line ``error: ...`` and exit code 2."""
    parser = Parser(prog=Path(__file__).name, description=__doc__.splitlines()[0])
    parser.add_argument("--policy", type=Path, default=DEFAULT_POLICY, help="the policy file (default: the shipped)")
    parser.add_argument("--out", type=Path, default=None, help="default: provenance.json beside the policy file")
    args = parser.parse_args(argv)
    try:
        record = provenance(args.policy)
    except (ValueError, FileNotFoundError) as exc:
        parser.error(str(exc))
    out = args.out or args.policy.parent / "provenance.json"
    atomic_write_text(out, json.dumps(record, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
