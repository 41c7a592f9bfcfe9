"""Top-down animations of recorded driving (``character-rl render``): the network's lanes from its .net.xml and
every vehicle as a dot coloured by its character, frame by frame, into a GIF (or an MP4 where ffmpeg exists).

The input is a trajectory table, whose rows (``lane_id``, ``lane_position_m``) are placed along the lanes' shapes
as SUMO does, or SUMO FCD output with its own ``x``, ``y``. The colour is c mapped linearly from the box C onto
RGB, so that a driver's weights read off its hue: red = c1 (speed), green = c2 (gap keeping), blue = c3 (lane
keeping); a vehicle without a character (SUMO's cars, or no estimate) is a hollow grey ring. An ``infer`` CSV
(``RenderConfig.characters``) colours by the estimates instead of the truth.
"""

from __future__ import annotations

import contextlib
import gzip
import math
import os
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from character_rl.atomic import atomic_output, pyplot
from character_rl.env.layout import CharacterSpace
from character_rl.scenario import load
from character_rl.scenario.files import check_range
from character_rl.trajectories.schema import CHARACTER_COLUMNS, SUFFIXES, check_output_path, read_trajectories

MAX_FRAMES = 300  # the default ``every`` draws at most this many frames: every 10th step of a 3000-step episode
OUT_SUFFIXES = (".gif", ".mp4")
FCD_SUFFIXES = (".xml", ".xml.gz")
ESTIMATE_COLUMNS = ("vehicle_id", *CHARACTER_COLUMNS)  # what a characters CSV (infer's output) must hold
COMPONENTS = ("speed", "gap keeping", "lane keeping")  # what c1, c2, c3 weigh (README)
FIGURE_IN = (8.0, 6.0)  # figure size, inches: the map (a net about as wide as high) and the legend beside it
DPI = 80  # 640 x 480 pixels per frame
VEHICLE_M = 5.0  # a dot's diameter, m: a car's length
MIN_DOT_PT = 3.0  # the smallest dot's diameter, points, on a large net
LANE_GREY = (0.78, 0.78, 0.78, 1.0)
EDGE_KNOWN = (0.1, 0.1, 0.1, 1.0)  # a coloured dot's rim, so that a pale one shows on the white ground
EDGE_UNKNOWN = (0.5, 0.5, 0.5, 1.0)  # the hollow ring of a vehicle without a character


@dataclass(frozen=True)
class RenderConfig:
    """A ``render`` job: ``trajectories`` (a table, .parquet/.csv, or SUMO FCD output, .xml/.xml.gz) drawn into
    ``out`` (.gif; .mp4 where matplotlib finds ffmpeg). ``net``: the .net.xml whose lanes are drawn (None: a
    table's scenario, named by its metadata; FCD without one is drawn without lanes). ``characters``: an ``infer``
    CSV whose estimates colour the vehicles instead of the truth. ``episode`` (None: the file's first); the window
    of steps ``start`` .. ``start + steps - 1`` (``steps`` None: to the episode's end), of which every ``every``-th
    is drawn (None: as few as keep to :data:`MAX_FRAMES` frames); ``fps``: frames per second of the animation."""

    trajectories: str | Path
    out: str | Path
    net: str | Path | None = None
    characters: str | Path | None = None
    episode: int | None = None
    start: int = 0
    steps: int | None = None
    every: int | None = None
    fps: int = 10

    def __post_init__(self) -> None:
        check_range("start", self.start, 0, integer=True)
        check_range("fps", self.fps, 1, integer=True)
        for name, low in (("episode", 0), ("steps", 1), ("every", 1)):
            if (value := getattr(self, name)) is not None:
                check_range(name, value, low, integer=True)


@dataclass(frozen=True)
class LaneShape:
    """One lane's polyline ``xy`` [k, 2] (m, the net's coordinates), the distance along it at each point
    ``along_m`` [k], and SUMO's lane length ``length_m``, on which positions are measured (it may differ from the
    polyline's: SUMO stretches positions onto the shape)."""

    xy: np.ndarray
    along_m: np.ndarray
    length_m: float

    def points(self, position_m: np.ndarray) -> np.ndarray:
        """[n, 2] points (m) at the positions ``position_m`` [n] along the lane, clamped to [0, its length]."""
        stretch = self.along_m[-1] / self.length_m if self.length_m > 0 else 0.0
        along = np.clip(position_m, 0.0, self.length_m) * stretch
        return np.stack([np.interp(along, self.along_m, self.xy[:, 0]),
                         np.interp(along, self.along_m, self.xy[:, 1])], axis=1)


@dataclass(frozen=True)
class Track:
    """One episode to draw: ``steps`` [T] its steps in order and ``times_s`` [T] their times (s); per vehicle
    position, sorted by step, its step ``row_steps`` [n], its point ``xy`` [n, 2] (m, front bumper),
    ``vehicle_ids`` [n] and true character ``characters`` [n, 3] (NaN: none) in the box ``space``."""

    name: str
    episode: int
    steps: np.ndarray
    times_s: np.ndarray
    row_steps: np.ndarray
    xy: np.ndarray
    vehicle_ids: np.ndarray
    characters: np.ndarray
    space: CharacterSpace


def character_colours(characters: np.ndarray, space: CharacterSpace | None = None) -> np.ndarray:
    """[n, 4] RGBA face colours of the characters [n, 3]: each c_k mapped linearly from [low_k, high_k] of C
    (default [0, 2]) onto [0, 1], clipped, as red, green, blue, opaque; a row with any NaN (no character) is
    transparent, drawn as a hollow grey ring."""
    space = space or CharacterSpace()
    c = np.asarray(characters, dtype=np.float64).reshape(-1, 3)
    known = np.isfinite(c).all(axis=1)
    out = np.zeros((len(c), 4))
    out[known, :3] = np.clip((c[known] - space.low_array) / (space.high_array - space.low_array), 0.0, 1.0)
    out[known, 3] = 1.0
    return out


def lane_shapes(net: str | Path) -> dict[str, LaneShape]:
    """Every lane of the SUMO network ``net`` by its id, junction-internal ones (``:<junction>_<n>_<k>``)
    included; one ValueError naming ``--net`` when the file is missing or no network."""
    import sumolib

    net = Path(net)
    if not net.is_file():
        raise ValueError(f"net (--net): file not found: {net}")
    try:
        sumo_net = sumolib.net.readNet(str(net), withInternal=True)
    except Exception as exc:  # sumolib's SAX parser raises parse, key and value errors alike
        raise ValueError(f"net (--net): {net} is not a SUMO network ({type(exc).__name__}: {exc})") from None
    shapes = {}
    for edge in sumo_net.getEdges(withInternal=True):
        for lane in edge.getLanes():
            xy = np.asarray(lane.getShape(), dtype=np.float64)[:, :2]
            along = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
            shapes[lane.getID()] = LaneShape(xy, along, float(lane.getLength()))
    if not shapes:
        raise ValueError(f"net (--net): {net} has no lanes")
    return shapes


def _check_lanes(lanes: pd.Series, shapes: dict[str, LaneShape], source: Path, net: Path) -> None:
    """Every lane id of ``lanes`` is one of the net's: else one ValueError naming a few of the others."""
    if unknown := sorted(set(lanes.unique()) - set(shapes)):
        raise ValueError(f"trajectories: {source} has vehicles on lane(s) {unknown[:3]}"
                         f"{f' and {len(unknown) - 3} more' if len(unknown) > 3 else ''} that are not part of {net}: "
                         "is the file of a run on another net? (give its own with --net)")


def _pick_episode(episodes: list[int], wanted: int | None, source: Path) -> int:
    """The episode to draw: ``wanted``, or the file's first (None)."""
    if not episodes:
        raise ValueError(f"trajectories: {source} holds no rows")
    if wanted is None:
        return episodes[0]
    if wanted not in episodes:
        shown = ", ".join(map(str, episodes[:10])) + (", ..." if len(episodes) > 10 else "")
        raise ValueError(f"episode (--episode): {wanted} is not in {source}; its episodes are {shown}")
    return wanted


def _scenario_net(scenario: str, source: Path) -> Path:
    """The .net.xml of a table's scenario, its metadata's ``scenario``: a scenario folder or a bare net, as written
    (relative to the working folder of the run), else relative to the table's folder."""
    for where in (Path(scenario), source.parent / scenario):
        if (where / "scenario.json").is_file():
            return Path(load(where).net)
        if where.is_file() and where.name.endswith(".net.xml"):
            return where
    raise ValueError(f"net (--net): the metadata of {source} names the scenario {scenario!r}, which is neither a "
                     "scenario folder nor a .net.xml from here; give the net with --net")


def read_table_track(source: Path, net: Path | None, episode: int | None) -> tuple[Track, dict[str, LaneShape]]:
    """One episode of a trajectory table (a version-2 one: it places its rows by ``lane_id``/``lane_position_m``)
    on ``net`` (None: its own scenario's), and the net's lanes."""
    df, meta = read_trajectories(source)
    if missing := [c for c in ("lane_id", "lane_position_m") if c not in df.columns]:
        raise ValueError(f"trajectories: {source} has no {'/'.join(missing)} column (a table of schema version 1): "
                         "record it again with `character-rl rollout` to draw it")
    number = _pick_episode(sorted(int(e) for e in pd.unique(df["episode"])), episode, source)
    rows = df[df["episode"] == number].sort_values("step", kind="stable")
    net = net or _scenario_net(str(meta.scenario), source)
    shapes = lane_shapes(net)
    _check_lanes(rows["lane_id"], shapes, source, net)
    xy = np.empty((len(rows), 2))
    position = rows["lane_position_m"].to_numpy(dtype=np.float64)
    for lane, at in rows.groupby("lane_id", sort=False).indices.items():
        xy[at] = shapes[lane].points(position[at])
    times = rows.groupby("step", sort=True)["time_s"].first()
    track = Track(source.name, number, times.index.to_numpy(dtype=np.int64), times.to_numpy(dtype=np.float64),
                  rows["step"].to_numpy(dtype=np.int64), xy, rows["vehicle_id"].to_numpy(dtype=str),
                  rows[list(CHARACTER_COLUMNS)].to_numpy(dtype=np.float64), meta.character_space)
    return track, shapes


def _fcd_vehicles(source: Path) -> tuple[np.ndarray, pd.DataFrame]:
    """(times [T] s, one row per ``<vehicle>``: step, the index of its ``<timestep>``, vehicle_id, x, y in m, lane
    ("" where SUMO wrote none)) of an FCD file; ``.gz`` is read compressed."""
    times: list[str | None] = []
    rows: list[tuple[int, str, str, str, str]] = []
    opener = gzip.open if source.name.lower().endswith(".gz") else open
    try:
        with opener(source, "rb") as handle:
            for _, elem in ET.iterparse(handle, events=("end",)):
                if elem.tag == "timestep":
                    for v in elem.iter("vehicle"):
                        if missing := [a for a in ("id", "x", "y") if a not in v.attrib]:
                            raise ValueError(f"trajectories: {source}: a <vehicle> at time {elem.get('time')} lacks "
                                             f"{missing}; SUMO's --fcd-output writes id, x, y")
                        rows.append((len(times), v.attrib["id"], v.attrib["x"], v.attrib["y"], v.get("lane", "")))
                    times.append(elem.get("time"))
                    elem.clear()
    except (ET.ParseError, gzip.BadGzipFile, EOFError) as exc:
        raise ValueError(f"trajectories: {source} is not valid XML ({exc})") from exc
    if not times:
        raise ValueError(f"trajectories: {source} has no <timestep>; is it SUMO --fcd-output?")
    frame = pd.DataFrame(rows, columns=["step", "vehicle_id", "x", "y", "lane"])
    values = {"time": pd.Series(times), "x": frame["x"], "y": frame["y"]}
    for what, text in values.items():
        number = pd.to_numeric(text, errors="coerce")
        if not np.isfinite(number.to_numpy(dtype=np.float64)).all():
            bad = text[~np.isfinite(number.to_numpy(dtype=np.float64))].iloc[0]
            raise ValueError(f"trajectories: {source}: a {what} is {bad!r}; it must be a finite number")
        values[what] = number
    frame["x"], frame["y"] = values["x"], values["y"]
    return values["time"].to_numpy(dtype=np.float64), frame


def read_fcd_track(source: Path, net: Path | None, episode: int | None) -> tuple[Track, dict[str, LaneShape]]:
    """A SUMO FCD file (one episode, 0) at its own x, y, and the lanes of ``net`` (None: none drawn, a warning);
    no vehicle has a character of its own."""
    if episode not in (None, 0):
        raise ValueError(f"episode (--episode): {source} is SUMO FCD output, which holds one episode, 0; got {episode}")
    times, rows = _fcd_vehicles(source)
    shapes: dict[str, LaneShape] = {}
    if net is None:
        warnings.warn(f"net (--net): none given for the FCD file {source}, so no lanes are drawn", stacklevel=3)
    else:
        shapes = lane_shapes(net)
        _check_lanes(rows.loc[rows["lane"] != "", "lane"], shapes, source, net)
    track = Track(source.name, 0, np.arange(len(times), dtype=np.int64), times, rows["step"].to_numpy(dtype=np.int64),
                  rows[["x", "y"]].to_numpy(dtype=np.float64), rows["vehicle_id"].to_numpy(dtype=str),
                  np.full((len(rows), 3), np.nan), CharacterSpace())
    return track, shapes


def read_track(trajectories: str | Path, net: str | Path | None,
               episode: int | None) -> tuple[Track, dict[str, LaneShape]]:
    """The episode to draw of a table or FCD file (by its suffix), and the lanes of its net."""
    source = Path(trajectories)
    if not source.is_file():
        raise ValueError(f"trajectories (--trajectories): file not found: {source}")
    name = source.name.lower()
    net_path = Path(net) if net is not None else None
    if name.endswith(FCD_SUFFIXES):
        return read_fcd_track(source, net_path, episode)
    if source.suffix.lower() in SUFFIXES:
        return read_table_track(source, net_path, episode)
    raise ValueError(f"trajectories (--trajectories): {source} must be a trajectory table ({', '.join(SUFFIXES)}) or "
                     f"SUMO FCD output ({', '.join(FCD_SUFFIXES)}); got suffix {source.suffix.lower() or 'none'!r}")


def read_estimates(path: str | Path, episode: int) -> pd.DataFrame:
    """The estimated c1, c2, c3 by vehicle id of an ``infer`` CSV (of ``episode``, where it has an ``episode``
    column); an empty cell (no estimate) reads as NaN."""
    path = Path(path)
    field = "characters (--characters)"
    if not path.is_file():
        raise ValueError(f"{field}: file not found: {path}")
    try:
        table = pd.read_csv(path, dtype={"vehicle_id": str})
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise ValueError(f"{field}: {path} is not a readable CSV ({exc})") from None
    if missing := [c for c in ESTIMATE_COLUMNS if c not in table.columns]:
        raise ValueError(f"{field}: {path} lacks the column(s) {missing}; it needs {list(ESTIMATE_COLUMNS)}, as "
                         "`character-rl infer` writes them")
    if "episode" in table.columns:
        if not (table["episode"] == episode).any():
            raise ValueError(f"{field}: {path} holds no estimates of episode {episode}; it has episodes "
                             f"{sorted(pd.unique(table['episode']).tolist())}")
        table = table[table["episode"] == episode]
    if (twice := table["vehicle_id"].duplicated()).any():
        raise ValueError(f"{field}: vehicle_id {table['vehicle_id'][twice].iloc[0]!r} appears more than once in {path}")
    values = table[list(CHARACTER_COLUMNS)].apply(pd.to_numeric, errors="coerce")
    if bad := [c for c in CHARACTER_COLUMNS if (values[c].isna() & table[c].notna()).any()]:
        raise ValueError(f"{field}: column(s) {bad} of {path} must hold numbers (or nothing, for no estimate)")
    return values.set_axis(table["vehicle_id"].to_numpy(), axis=0)


def frame_steps(steps: np.ndarray, start: int, count: int | None, every: int | None) -> np.ndarray:
    """The steps drawn: those of ``steps`` in [start, start + count) (``count`` None: to the end), every
    ``every``-th of them (None: the smallest stride that keeps to :data:`MAX_FRAMES` frames)."""
    end = math.inf if count is None else start + count
    window = steps[(steps >= start) & (steps < end)]
    if not window.size:
        held = f"steps {int(steps[0])}..{int(steps[-1])}" if steps.size else "no steps"
        raise ValueError(f"start/steps (--start/--steps): the window [{start}, {end}) holds none of the episode's "
                         f"steps (it has {held})")
    return window[:: every or max(1, math.ceil(window.size / MAX_FRAMES))]


def _mapping_text(space: CharacterSpace) -> str:
    """How a colour reads, for the figure's text box."""
    low, high = space.low_array, space.high_array
    scale = (f"c / {high[0]:g}" if not low.any() and (high == high[0]).all()
             else f"(c - {tuple(low.tolist())}) / {tuple((high - low).tolist())}")
    return f"colour (r, g, b) = {scale}\n" + "\n".join(
        f"{colour} = c{k + 1} {what}" for k, (colour, what) in enumerate(zip(("red", "green", "blue"), COMPONENTS,
                                                                           strict=True)))


def _legend(ax: Any, title: str, none_label: str) -> None:
    """The colour legend: a pure c_k per component, the hollow ring of no character."""
    from matplotlib.lines import Line2D

    def dot(face: Any, edge: Any, label: str) -> Line2D:
        return Line2D([], [], marker="o", ls="", ms=7, mfc=face, mec=edge, label=label)

    handles = [dot(rgb, EDGE_KNOWN, f"c{k + 1} high: {what}")
               for k, (rgb, what) in enumerate(zip(("red", "lime", "blue"), COMPONENTS, strict=True))]
    handles.append(dot("none", EDGE_UNKNOWN, none_label))
    ax.legend(handles=handles, title=title, loc="upper left", fontsize=8, title_fontsize=8, alignment="left",
              frameon=False)


def _extent(shapes: dict[str, LaneShape], xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) corners (m) of what is drawn: the lanes, else the vehicles, with a margin."""
    points = np.concatenate([s.xy for s in shapes.values()]) if shapes else xy
    if not len(points):
        return np.zeros(2), np.ones(2)
    low, high = points.min(axis=0), points.max(axis=0)
    margin = 0.05 * (high - low).max() + VEHICLE_M
    return low - margin, high + margin


def _figure(track: Track, shapes: dict[str, LaneShape], legend_title: str, none_label: str) -> tuple[Any, Any, Any]:
    """The figure with the lanes drawn once, the (empty) dots and the title to update each frame."""
    from matplotlib.collections import LineCollection

    fig, (ax, side) = pyplot().subplots(1, 2, figsize=FIGURE_IN, dpi=DPI, width_ratios=(3.0, 1.2))
    if shapes:
        ax.add_collection(LineCollection([s.xy for s in shapes.values()], colors=[LANE_GREY], linewidths=0.8))
    low, high = _extent(shapes, track.xy)
    ax.set_xlim(low[0], high[0])
    ax.set_ylim(low[1], high[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    side.axis("off")  # the legend's panel: beside the map, over no vehicle
    _legend(side, legend_title, none_label)
    side.text(0.05, 0.7, _mapping_text(track.space), transform=side.transAxes, va="top", fontsize=8)
    title = fig.suptitle("t = 0.0 s", fontsize=10)  # a title's room before the layout; each frame sets its text
    fig.tight_layout()
    fig.canvas.draw()  # fixes the axes' box (equal aspect), which sizes the dots in metres
    points_per_m = ax.get_window_extent().width * 72.0 / fig.dpi / (high[0] - low[0])
    size = max(VEHICLE_M * points_per_m, MIN_DOT_PT) ** 2
    dots = ax.scatter(np.empty(0), np.empty(0), s=size, linewidths=0.7, zorder=3)
    return fig, dots, title


def _writer(suffix: str, fps: int) -> Any:
    """matplotlib's movie writer for ``suffix``."""
    from matplotlib import animation

    return animation.PillowWriter(fps=fps) if suffix == ".gif" else animation.FFMpegWriter(fps=fps)


@contextlib.contextmanager
def _suffixed(tmp: Path, suffix: str) -> Iterator[Path]:
    """A path beside ``tmp`` that ends in ``suffix`` (the writers choose the format by it; atomic_output's file ends
    in .tmp), moved onto ``tmp`` on success and deleted on error."""
    target = tmp.with_name(tmp.name + suffix)
    try:
        yield target
        os.replace(target, tmp)
    finally:
        target.unlink(missing_ok=True)


def write_animation(fig: Any, n_frames: int, draw: Callable[[int], None], out: Path, fps: int,
                    progress: bool = True) -> None:
    """Draw frames 0 .. ``n_frames - 1`` (``draw(i)`` updates the figure) into ``out`` atomically: no partial
    file on an error or an interrupt, whichever frame it comes at; closes ``fig``."""
    import matplotlib

    writer = _writer(out.suffix.lower(), fps)
    try:
        with (atomic_output(out) as tmp, _suffixed(tmp, out.suffix.lower()) as target,
              matplotlib.rc_context({"savefig.bbox": None})):  # frames of one size, as the writers need
            writer.setup(fig, str(target), dpi=DPI)
            try:
                for i in tqdm(range(n_frames), desc="render", unit="frame", disable=not progress):
                    draw(i)
                    writer.grab_frame()
            except BaseException:
                with contextlib.suppress(Exception):  # ends ffmpeg's process; what it made is deleted
                    writer.finish()
                raise
            writer.finish()
    finally:
        pyplot().close(fig)


def _check_out(out: str | Path) -> Path:
    """``out`` if an animation can be written there: .gif, or .mp4 where matplotlib finds ffmpeg."""
    path = check_output_path(out, OUT_SUFFIXES)
    if path.suffix.lower() == ".mp4":
        from matplotlib import animation

        if not animation.writers.is_available("ffmpeg"):
            raise ValueError(f"out (--out): {path}: an .mp4 needs ffmpeg, which matplotlib does not find here; "
                             "install ffmpeg, or write a .gif")
    return path


def run_render(config: RenderConfig, progress: bool = True) -> Path:
    """The ``render`` job: read the episode, colour every vehicle by its true character (or its estimate from
    ``config.characters``) and write the animation of the chosen steps to ``config.out``; returns its path.
    Every input is checked before the first frame is drawn."""
    out = _check_out(config.out)
    track, shapes = read_track(config.trajectories, config.net, config.episode)
    frames = frame_steps(track.steps, config.start, config.steps, config.every)
    characters, legend_title, none_label = track.characters, "true character c", "no character (SUMO's cars)"
    if config.characters is not None:
        estimates = read_estimates(config.characters, track.episode)
        characters = estimates.reindex(track.vehicle_ids).to_numpy(dtype=np.float64)
        legend_title, none_label = f"estimated c ({Path(config.characters).name})", "no estimate"
    faces = character_colours(characters, track.space)
    edges = np.where(faces[:, 3:] > 0, EDGE_KNOWN, EDGE_UNKNOWN)
    first = np.searchsorted(track.row_steps, frames, side="left")
    last = np.searchsorted(track.row_steps, frames, side="right")
    times = track.times_s[np.searchsorted(track.steps, frames)]
    fig, dots, title = _figure(track, shapes, legend_title, none_label)

    def draw(i: int) -> None:
        rows = slice(first[i], last[i])
        dots.set_offsets(track.xy[rows])
        dots.set_facecolors(faces[rows])
        dots.set_edgecolors(edges[rows])
        title.set_text(f"{track.name}, episode {track.episode}: t = {times[i]:.1f} s (step {frames[i]}), "
                       f"{last[i] - first[i]} vehicles")

    write_animation(fig, len(frames), draw, out, config.fps, progress)
    return out
