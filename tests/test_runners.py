"""The runner scripts (runners/*.py): bad input is one line ``error: ...`` and exit code 2, before any work."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

from character_rl.trajectories.schema import write_trajectories
from character_rl.trajectories.table import recording_frame
from tests.helpers import META, ROOT, load_script, ring_recording, small_policy

RUNNERS = sorted((ROOT / "runners").glob("*.py"))


def _ablation() -> ModuleType:
    return load_script(ROOT / "runners" / "ablation.py")


def _state_offsets() -> ModuleType:
    return load_script(ROOT / "runners" / "state_offsets.py")


def _one_error(script: ModuleType, argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """The one stderr line of ``script.main(argv)``, which must exit with code 2."""
    with pytest.raises(SystemExit) as info:
        script.main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


def test_every_runner_is_covered_here() -> None:
    assert [p.name for p in RUNNERS] == ["ablation.py", "figure7.py", "learner_hash.py", "neighbour_agreement.py",
                                         "roundabout_check.py", "safety_counts.py", "shipped_provenance.py",
                                         "state_offsets.py"]


@pytest.mark.parametrize("script", RUNNERS, ids=lambda p: p.name)
def test_a_runner_run_as_a_script_prints_one_error_line_and_no_traceback(tmp_path: Path, script: Path) -> None:
    blocker = tmp_path / "afile"
    blocker.write_text("")
    bad = {"ablation.py": ["--out", str(blocker)], "learner_hash.py": ["--updates", "0"],
           "safety_counts.py": ["--steps", "0"], "roundabout_check.py": ["--laps", "9"],
           "neighbour_agreement.py": ["--scenario", str(tmp_path / "nope")],
           "shipped_provenance.py": ["--policy", str(tmp_path / "nope.pt")],
           "state_offsets.py": [str(tmp_path / "nope.parquet")],
           "figure7.py": ["--out", str(tmp_path / "f7"), "--policies", *(str(tmp_path / "nope.pt") for _ in range(3))]}
    done = subprocess.run([sys.executable, str(script), *bad[script.name]], capture_output=True, text=True,
                          cwd=tmp_path, timeout=60)
    assert done.returncode == 2 and done.stdout == ""
    assert len(done.stderr.splitlines()) == 1 and done.stderr.startswith("error: "), done.stderr


@pytest.mark.parametrize(("argv", "needle"), [
    (["--seeds", "-1"], "error: argument --seeds: must be an integer >= 0, got -1"),
    (["--seeds", "0", "1", "0"], "error: --seeds: each seed once"),
    (["--parallel", "0"], "error: argument --parallel: must be an integer >= 1, got 0"),
    (["--variants", "fancy"], "error: argument --variants: invalid choice: 'fancy'"),
])
def test_bad_ablation_options_are_refused_before_any_training(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, argv: list[str], needle: str
) -> None:
    ablation = _ablation()
    monkeypatch.setattr(ablation, "ablate", lambda *a: pytest.fail("work started"))
    out = tmp_path / "abl"
    assert _one_error(ablation, ["--out", str(out), *argv], capsys).startswith(needle)
    assert not out.exists()


def test_an_ablation_out_that_is_a_file_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    ablation = _ablation()
    monkeypatch.setattr(ablation, "train", lambda *a: pytest.fail("training started"))
    blocker = tmp_path / "afile"
    blocker.write_text("keep")
    assert _one_error(ablation, ["--out", str(blocker)], capsys).startswith(f"error: --out: {blocker} is a file")
    assert _one_error(ablation, ["--out", str(blocker / "abl")], capsys).startswith(f"error: --out: {blocker} is a")
    assert blocker.read_text() == "keep"


def test_bad_state_offsets_input_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    script = _state_offsets()
    missing = str(tmp_path / "nope.parquet")
    run = tmp_path / "run"
    run.mkdir()
    small_policy().save(run / "policy.pt")
    cases = [
        ([missing], f"error: trajectories: file not found: {missing}"),
        ([str(tmp_path / "fcd.xml")], f"error: trajectories: {tmp_path / 'fcd.xml'} must be a trajectory table "
                                      "(.parquet, .csv), got suffix '.xml'"),
        ([missing, "--policy", str(tmp_path / "nope.pt")], "error: policy file not found: "),
        ([missing, "--policy", str(run)], f"error: policy: {run} is a folder; its policy is {run / 'policy.pt'}"),
        ([missing, "--steps", "0"], "error: argument --steps: must be an integer >= 1, got 0"),
        ([missing, "--c-lr", "-1"], "error: --c-lr: must be a finite number > 0, got -1"),
        ([missing, "--offset-lr", "nan"], "error: --offset-lr: must be a number in [0, inf], got nan"),
    ]
    for argv, needle in cases:
        assert _one_error(script, argv, capsys).startswith(needle), argv


def test_state_offsets_refuses_trajectories_without_a_known_character(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    script = _state_offsets()
    monkeypatch.setattr(script, "run", lambda *a: pytest.fail("work started"))
    path = tmp_path / "traffic.csv"
    write_trajectories(recording_frame(ring_recording(steps=30), 0, META), META, path)  # characters unknown
    assert _one_error(script, [str(path)], capsys).startswith(
        f"error: trajectories: {path} holds no vehicle of known character")


def test_the_ablation_trains_each_variant_and_seed_in_its_own_folder_and_tabulates_them(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """The work itself stood in for: which runs go where, and the table written from their measures."""
    ablation = _ablation()
    trained: list[tuple[str, str, int]] = []
    monkeypatch.setattr(ablation, "train", lambda run, variant, seed: trained.append((run.name, variant, seed)))
    monkeypatch.setattr(ablation, "evaluate", lambda run: {"rho_c1": float(len(run.name))})
    ablation.main(["--out", str(tmp_path / "abl"), "--variants", "plain", "decomposed", "--seeds", "0", "3"])
    assert sorted(trained) == [("decomposed_seed0", "decomposed", 0), ("decomposed_seed3", "decomposed", 3),
                               ("plain_seed0", "plain", 0), ("plain_seed3", "plain", 3)]
    table = (tmp_path / "abl" / "ablation.csv").read_text().splitlines()
    assert table == ["variant,seed,rho_c1", "plain,0,11.0", "plain,3,11.0", "decomposed,0,16.0", "decomposed,3,16.0"]
    assert "| plain | 0 | 11.00 |" in capsys.readouterr().out


def test_a_failed_ablation_job_is_one_error_line_naming_its_log(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    ablation = _ablation()
    monkeypatch.setattr(ablation.sys, "executable", "false")  # every character-rl job "fails" at once
    with pytest.raises(SystemExit) as info:
        ablation.main(["--out", str(tmp_path / "abl"), "--variants", "plain", "--seeds", "0"])
    err = capsys.readouterr().err.splitlines()  # the progress bar's lines, then the one error
    assert info.value.code == 2 and not [line for line in err if "Traceback" in line]
    assert err[-1].startswith("error: character-rl train ") and "failed (exit 1); see " in err[-1]
    assert err[-1].endswith(f"{tmp_path / 'abl' / 'plain_seed0.train.log'} (see ablation.py --help)")


def test_the_learner_fingerprint_repeats_and_tells_learners_apart() -> None:
    fingerprint = load_script(ROOT / "runners" / "learner_hash.py").fingerprint
    from character_rl.rl.td3 import TD3Config
    config = TD3Config(hidden=(8,), batch_size=16)
    first = fingerprint(config, 3)
    assert fingerprint(config, 3) == first and len(first) == 64
    assert fingerprint(config, 4) != first and fingerprint(TD3Config(hidden=(8,), batch_size=16, tau=0.5), 3) != first
