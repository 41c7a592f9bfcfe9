"""``character-rl render``: top-down GIFs of a rollout table and of SUMO FCD output on a small roundabout, each
vehicle's colour its character, and every bad input one error with no file left behind.

The scenario is ``character-rl scenario roundabout --lanes 2 --arms 4 --demand 600``; the shipped policy drives 4
agents among its flows for 60 steps; SUMO alone runs it for 10 s of FCD.
"""

from __future__ import annotations

import argparse
import subprocess
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from matplotlib import animation
from PIL import Image

from character_rl.analysis.render import (
    MAX_FRAMES,
    RenderConfig,
    character_colours,
    frame_steps,
    lane_shapes,
    write_animation,
)
from character_rl.atomic import pyplot
from character_rl.cli import build_parser, main
from character_rl.env.layout import CharacterSpace
from character_rl.paths import DEFAULT_SCENARIO
from character_rl.sim.binaries import sumo_binary
from character_rl.trajectories.schema import WORLD_COLUMNS, read_trajectories, write_trajectories
from tests.helpers import record_rollout


@pytest.fixture(scope="module")
def rb(roundabout: Path) -> Path:
    return roundabout


@pytest.fixture(scope="module")
def table(roundabout: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record_rollout(roundabout, tmp_path_factory.mktemp("traj") / "rb.parquet", 4, 60)


@pytest.fixture(scope="module")
def fcd(rb: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("fcd") / "fcd.xml"
    subprocess.run([sumo_binary("sumo"), "-c", str(rb / "roundabout.sumocfg"), "--end", "10", "--fcd-output",
                    str(out), "--no-step-log"], check=True, capture_output=True, timeout=120)
    return out


def _frames(gif: Path) -> list[np.ndarray]:
    """Every frame of a GIF as an RGB array [H, W, 3]."""
    with Image.open(gif) as image:
        assert image.format == "GIF"
        frames = []
        for i in range(image.n_frames):
            image.seek(i)
            frames.append(np.asarray(image.convert("RGB")))
    return frames


def _leftovers(folder: Path) -> list[str]:
    """Temporary files of an output left in ``folder``."""
    return [p.name for p in folder.iterdir() if p.name.startswith(".")]


def test_a_rollout_table_renders_the_chosen_steps_as_gif_frames(table: Path, tmp_path: Path) -> None:
    out = tmp_path / "anim.gif"
    assert main(["render", "--trajectories", str(table), "--start", "10", "--steps", "20", "--every", "5",
                 "--fps", "5", "--out", str(out)]) == 0
    frames = _frames(out)  # steps 10, 15, 20, 25
    assert len(frames) == 4 and frames[0].shape == (480, 640, 3)
    assert not np.array_equal(frames[0], frames[-1])  # the vehicles moved (and the time in the title)
    assert _leftovers(tmp_path) == []


def test_sumo_fcd_renders_on_its_net_and_without_one(fcd: Path, tmp_path: Path, rb: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    n_steps = sum(1 for _ in ET.parse(fcd).iter("timestep"))
    assert any(True for _ in ET.parse(fcd).iter("vehicle"))
    with_net, without = tmp_path / "net.gif", tmp_path / "bare.gif"
    assert main(["render", "--trajectories", str(fcd), "--net", str(rb / "roundabout.net.xml"), "--every", "20",
                 "--out", str(with_net)]) == 0
    assert len(_frames(with_net)) == -(-n_steps // 20)
    assert main(["render", "--trajectories", str(fcd), "--steps", "3", "--out", str(without)]) == 0
    assert len(_frames(without)) == 3
    assert "warning: net (--net): none given" in capsys.readouterr().err


def test_the_colour_is_the_character_scaled_onto_rgb() -> None:
    c = np.array([[2.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.0, 2.0, 1.0], [3.0, -1.0, 0.5], [np.nan, 1.0, 1.0]])
    # out of C: clipped to its edge; no character (NaN): transparent
    expected = np.array([[1, 0, 0, 1], [0.5, 0.5, 0.5, 1], [0, 1, 0.5, 1], [1, 0, 0.25, 1], [0, 0, 0, 0]])
    np.testing.assert_allclose(character_colours(c), expected)
    space = CharacterSpace(low=(0.0, 0.0, 1.0), high=(1.0, 4.0, 2.0))
    np.testing.assert_allclose(character_colours(np.array([0.5, 2.0, 1.5]), space), [[0.5, 0.5, 0.5, 1.0]])


def test_a_vehicle_takes_the_colour_of_its_estimated_character(table: Path, tmp_path: Path) -> None:
    """One agent estimated as pure c1, then as pure c3: the two frames differ only at its dot, red in the one and
    blue in the other; every other vehicle, without an estimate, is a hollow grey ring in both."""
    df, _ = read_trajectories(table)
    agent = sorted(df.loc[df["is_agent"], "vehicle_id"].unique())[0]
    frames = []
    for name, c in (("red", (2.0, 0.0, 0.0)), ("blue", (0.0, 0.0, 2.0))):
        (tmp_path / name).mkdir()
        csv = tmp_path / name / "estimates.csv"  # one name: the legend, which names the file, is the same
        pd.DataFrame({"vehicle_id": [agent, "nobody"], "c1": [c[0], None], "c2": [c[1], None],
                      "c3": [c[2], None]}).to_csv(csv, index=False)
        out = tmp_path / f"{name}.gif"
        assert main(["render", "--trajectories", str(table), "--characters", str(csv), "--steps", "1",
                     "--out", str(out)]) == 0
        frames.extend(np.asarray(f, dtype=np.int64) for f in _frames(out))
    red, blue = frames
    dot = np.abs(red - blue).sum(axis=-1) > 60
    red_minus_blue = (red - blue)[dot][:, [0, 2]].mean(axis=0)  # the dot's (red, blue), red frame less blue
    assert 5 <= dot.sum() < 200  # one dot of a few pixels' diameter
    assert red_minus_blue[0] > 60 and red_minus_blue[1] < -60


def test_a_lane_position_is_placed_where_sumo_draws_it(rb: Path, fcd: Path) -> None:
    """A table's (lane_id, lane_position_m) placed on the lane's shape is SUMO's own x, y (FCD holds both, to the
    cm), junction-internal lanes included; positions off the lane are clamped to its ends."""
    shapes = lane_shapes(rb / "roundabout.net.xml")
    assert any(lane.startswith(":") for lane in shapes)
    vehicles = list(ET.parse(fcd).iter("vehicle"))
    placed = np.array([shapes[v.attrib["lane"]].points(np.array([float(v.attrib["pos"])]))[0] for v in vehicles])
    sumo = np.array([[float(v.attrib["x"]), float(v.attrib["y"])] for v in vehicles])
    assert len(vehicles) > 20 and np.hypot(*(placed - sumo).T).max() < 0.02
    lane = shapes["in0_0"]
    ends = lane.points(np.array([-3.0, 0.0, lane.length_m, lane.length_m + 9.0]))
    np.testing.assert_allclose(ends, lane.xy[[0, 0, -1, -1]])


def test_the_default_stride_keeps_to_300_frames() -> None:
    assert MAX_FRAMES == 300
    three_thousand = frame_steps(np.arange(3000), 0, None, None)
    assert len(three_thousand) == 300 and three_thousand[1] == 10
    assert frame_steps(np.arange(60), 0, None, None).tolist() == list(range(60))
    assert frame_steps(np.arange(100), 95, 20, 2).tolist() == [95, 97, 99]


def _option_help(option: str) -> str:
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)).choices["render"]
    return next(a.help for a in sub._actions if option in a.option_strings and a.help)


def test_the_render_help_names_renderconfigs_defaults() -> None:
    config = RenderConfig(trajectories="t.parquet", out="a.gif")
    assert config.start == 0 and config.fps == 10 and config.every is None and config.steps is None
    assert f"(default {config.start})" in _option_help("--start")
    assert f"(default {config.fps})" in _option_help("--fps")
    assert f"at most {MAX_FRAMES} frames" in _option_help("--every")
    args = build_parser().parse_args(["render", "--trajectories", "t", "--out", "o.gif"])
    assert all(getattr(args, name) is None for name in ("net", "characters", "episode", "start", "steps", "every",
                                                        "fps"))


def _version_1(table: Path, out: Path) -> Path:
    df, meta = read_trajectories(table)
    return write_trajectories(df.drop(columns=[c for c in WORLD_COLUMNS if c in df.columns]), meta, out)


@pytest.mark.parametrize(
    ("case", "needle"),
    [
        ("missing", "trajectories (--trajectories): file not found"),
        ("suffix", "must be a trajectory table (.parquet, .csv) or SUMO FCD output (.xml, .xml.gz); got suffix '.txt'"),
        ("episode", "episode (--episode): 3 is not in"),
        ("window", "start/steps (--start/--steps): the window [5000, inf) holds none of the episode's steps"),
        ("characters", "characters (--characters):"),
        ("estimates of another episode", "holds no estimates of episode 0; it has episodes [5]"),
        ("no net", "net (--net): the metadata of"),
        ("version 1", "no lane_id/lane_position_m column (a table of schema version 1): record it again with "
                      "`character-rl rollout`"),
        ("other net", "is the file of a run on another net?"),
        ("out suffix", "suffix must be one of ('.gif', '.mp4'), got '.png'"),
        ("mp4", "an .mp4 needs ffmpeg"),
    ],
)
def test_each_bad_input_is_one_error_and_no_file(case: str, needle: str, table: Path, fcd: Path, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    if case == "mp4" and animation.writers.is_available("ffmpeg"):
        pytest.skip("ffmpeg is installed here: .mp4 works")
    out = tmp_path / "anim.gif"
    options = {"--trajectories": str(table)}
    if case == "missing":
        options["--trajectories"] = str(tmp_path / "none.parquet")
    elif case == "suffix":
        (tmp_path / "t.txt").write_text("x")
        options["--trajectories"] = str(tmp_path / "t.txt")
    elif case == "episode":
        options["--episode"] = "3"
    elif case == "window":
        options["--start"] = "5000"
    elif case == "characters":
        (tmp_path / "c.csv").write_text("vehicle_id,c1,c2\nagent_0,1,1\n")
        options["--characters"] = str(tmp_path / "c.csv")
        needle += f" {tmp_path / 'c.csv'} lacks the column(s) ['c3']"
    elif case == "estimates of another episode":
        (tmp_path / "c.csv").write_text("episode,vehicle_id,c1,c2,c3\n5,agent_0,1,1,1\n")
        options["--characters"] = str(tmp_path / "c.csv")
    elif case == "no net":
        df, meta = read_trajectories(table)
        options["--trajectories"] = str(write_trajectories(df, replace(meta, scenario="gone"), tmp_path / "t.csv"))
        needle += f" {tmp_path / 't.csv'} names the scenario 'gone', which is neither"
    elif case == "version 1":
        options["--trajectories"] = str(_version_1(table, tmp_path / "v1.parquet"))
    elif case == "other net":
        options = {"--trajectories": str(fcd), "--net": str(DEFAULT_SCENARIO / "ring.net.xml")}
    elif case in ("out suffix", "mp4"):
        out = tmp_path / ("anim.png" if case == "out suffix" else "anim.mp4")
    assert main(["render", *(x for pair in options.items() for x in pair), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and needle in err[0], err
    assert not out.exists() and _leftovers(tmp_path) == []


@pytest.mark.parametrize("failing_frame", [0, 2])
def test_a_render_that_fails_midway_leaves_no_file(tmp_path: Path, failing_frame: int) -> None:
    out = tmp_path / "anim.gif"

    def figure() -> tuple[object, Callable[[int], None]]:
        fig = pyplot().figure(figsize=(2, 2), dpi=40)
        text = fig.text(0.5, 0.5, "")
        return fig, lambda i: text.set_text(str(i))

    fig, label = figure()

    def draw(i: int) -> None:
        if i == failing_frame:
            raise KeyboardInterrupt
        label(i)

    with pytest.raises(KeyboardInterrupt):
        write_animation(fig, 5, draw, out, fps=10, progress=False)
    assert not out.exists() and _leftovers(tmp_path) == []
    fig, label = figure()
    write_animation(fig, 3, label, out, fps=10, progress=False)
    assert len(_frames(out)) == 3 and _leftovers(tmp_path) == []
