"""The package as a user gets it: the sdist and the wheel that `python -m build` makes, the wheel installed alone
into a fresh venv, and the commands run there from a folder outside the checkout."""

from __future__ import annotations

import os
import shutil
import site
import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

import pandas as pd
import pytest

from character_rl import __version__
from tests.helpers import ROOT

SOURCES = ("pyproject.toml", "README.md", "character_rl")  # what the sdist is made of
PACKAGE_DATA = ("assets/policy.pt", "assets/provenance.json", "assets/roundabout/policy.pt",
                "assets/roundabout/provenance.json", *(f"assets/figure7/c{k}/{f}" for k in (1, 2, 3)
                                                       for f in ("policy.pt", "provenance.json")),
                "presets/quick.toml", "presets/paper.toml", "py.typed", "__main__.py")
TINY_TRAIN = """\
total_env_steps = 40
buffer_capacity = 5_000
learning_starts = 64
random_env_steps = 10
checkpoint_every = 40
[env]
n_agents = 6
episode_steps = 20
[td3]
batch_size = 32
hidden = [16, 16]
"""


@pytest.fixture(scope="module")
def dist(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder with the sdist and the wheel built from it, from a copy of the checkout's sources (so that the
    build writes nothing into the checkout)."""
    root = tmp_path_factory.mktemp("build")
    for name in SOURCES:
        source = ROOT / name
        if source.is_dir():
            shutil.copytree(source, root / "src" / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            (root / "src").mkdir(exist_ok=True)
            shutil.copy2(source, root / "src" / name)
    done = subprocess.run([sys.executable, "-m", "build", "--no-isolation", "--outdir", str(root / "dist"),
                           str(root / "src")], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    return root / "dist"


def test_the_sdist_and_the_wheel_hold_the_package_and_its_data(dist: Path) -> None:
    (wheel,) = dist.glob(f"character_rl-{__version__}-py3-none-any.whl")
    (sdist,) = dist.glob(f"character_rl-{__version__}.tar.gz")
    with zipfile.ZipFile(wheel) as whl, tarfile.open(sdist) as tar:
        names, members = whl.namelist(), {n.removeprefix(f"character_rl-{__version__}/") for n in tar.getnames()}
    assert {name.split("/")[0] for name in names} == {"character_rl", f"character_rl-{__version__}.dist-info"}
    assert {f"character_rl/{name}" for name in PACKAGE_DATA} <= set(names)
    assert f"character_rl-{__version__}.dist-info/entry_points.txt" in names
    assert {"pyproject.toml", "README.md", "PKG-INFO"} <= members
    assert {f"character_rl/{name}" for name in PACKAGE_DATA} <= members
    assert {n for n in names if n.startswith("character_rl/")} <= members  # the wheel came from the sdist alone


def _fresh_venv(root: Path, wheel: Path) -> Path:
    """A venv with only ``wheel`` installed in it (no dependencies) that imports the running interpreter's packages
    after its own (a ``.pth`` naming their folders: ``--system-site-packages`` would give the base interpreter's);
    its ``bin`` folder."""
    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    # pip of this environment installs into the fresh one, before the .pth exists: so it sees no character-rl
    # already installed here (an editable install of the checkout, say)
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "--no-index",
                    "--quiet", "--disable-pip-version-check", str(wheel)], check=True)
    own = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                         capture_output=True, text=True, check=True).stdout.strip()
    (Path(own) / "test_environment.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    return venv / "bin"


def test_the_wheel_alone_runs_the_commands_outside_the_checkout(dist: Path, tmp_path: Path) -> None:
    (wheel,) = dist.glob("*.whl")
    bin_dir = _fresh_venv(tmp_path, wheel)
    work, cache = tmp_path / "work", tmp_path / "cache"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "SUMO_HOME")}
    env["XDG_CACHE_HOME"] = str(cache)  # the default ring is built there, not in the user's own cache

    def run(*argv: str) -> str:
        done = subprocess.run([str(bin_dir / argv[0]), *argv[1:]], cwd=work, env=env, capture_output=True,
                              text=True)
        assert done.returncode == 0, f"{argv}: {done.stderr[-2000:]}"
        return done.stdout

    where = run("python", "-c", "import character_rl.config as c; print(c.__file__); print(c.PRESET_DIR)").split()
    assert all(Path(p).is_relative_to(tmp_path / "venv") for p in where), where  # the wheel, not the checkout
    version = run("character-rl", "--version")
    assert version.startswith(f"character-rl {__version__} (SUMO 1.28.0, torch ") and version == run(
        "python", "-m", "character_rl", "--version")
    (work / "tiny.toml").write_text(TINY_TRAIN)
    run("character-rl", "train", "--preset", "quick", "--config", "tiny.toml", "--out", "run")
    assert (work / "run" / "policy.pt").is_file()
    run("character-rl", "rollout", "--steps", "60", "--agents", "4", "--out", "traj.parquet")
    assert (cache / "character-rl" / __version__ / "ring_3lane_300m" / "scenario.json").is_file()
    run("character-rl", "infer", "--trajectories", "traj.parquet", "--iterations", "20", "--restarts", "1",
        "--window", "50", "--out", "characters.csv")
    assert len(pd.read_csv(work / "characters.csv")) >= 4
    run("character-rl", "scenario", "ring", "--lanes", "2", "--length", "200", "--out", "my_ring")
    assert (work / "my_ring" / "ring.sumocfg").is_file()
    # the shipped roundabout by name: built once into the cache, driven by its own shipped policy
    run("character-rl", "rollout", "--scenario", "roundabout", "--steps", "60", "--agents", "4", "--out", "rb.parquet")
    assert (cache / "character-rl" / __version__ / "roundabout_2lane_4arm" / "scenario.json").is_file()
    assert "trip" in pd.read_parquet(work / "rb.parquet").columns
