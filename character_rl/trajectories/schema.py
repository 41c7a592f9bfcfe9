"""Recorded trajectories: a long table, one row per (episode, vehicle, step), versioned (docs/trajectories.md).

A row holds what an observer of one vehicle sees at step ``t`` and what it did between ``t`` and ``t + 1``: the
keys (:data:`KEY_COLUMNS`), the 14 observation values in physical units ``o_<name>`` and scaled to [-1, 1] as the
policy saw them ``s_<name>``, the observed action (``accel_observed_mps2 = (v_{t+1} - v_t) / dt``,
``lane_change_observed = k_{t+1} - k_t``), the commanded proto-actions (NaN for SUMO-driven vehicles), the target
velocity and the true character (NaN when unknown). A vehicle's last step has no successor and therefore no row.
File-level facts live in :class:`TrajectoryMeta`: Parquet key-value metadata under :data:`META_KEY`, or for CSV a
first line ``# character-rl-trajectories {json}``. Extra columns are kept after the schema's own.
"""

from __future__ import annotations

import csv
import json
import os
from dataclasses import MISSING, asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from character_rl.atomic import atomic_output
from character_rl.env.layout import OBS_NAMES, CharacterSpace
from character_rl.env.safety import SafetyConfig
from character_rl.paths import check_writable_folder

SCHEMA_VERSION = 2
META_KEY = "character-rl-trajectories"
SOURCES = ("rollout", "fcd")
SUFFIXES = (".parquet", ".csv")

KEY_COLUMNS: tuple[str, ...] = ("episode", "step", "time_s", "vehicle_id", "is_agent")
OBS_PHYS_COLUMNS: tuple[str, ...] = tuple(f"o_{name}" for name in OBS_NAMES)
OBS_SCALED_COLUMNS: tuple[str, ...] = tuple(f"s_{name}" for name in OBS_NAMES)
OBSERVED_ACTION_COLUMNS: tuple[str, ...] = ("accel_observed_mps2", "lane_change_observed")
COMMANDED_COLUMNS: tuple[str, ...] = ("accel_proto_commanded", "lane_proto_commanded")
CHARACTER_COLUMNS: tuple[str, ...] = ("c1", "c2", "c3")
# Written by the state smoother (not part of the stored schema): the smoothed std of each neighbour slot's
# gap (m, ``sd_dp_<slot>``) and relative speed (m/s, ``sd_dv_<slot>``); 0 where the value is known exactly.
STATE_STD_COLUMNS: tuple[str, ...] = tuple(
    f"sd_{name}" for kind in ("dp_", "dv_") for name in OBS_NAMES if name.startswith(kind)
)
# Also written by the smoother: the std (m/s) of the own speed, whose one error is the offset shared by the
# whole series, and per neighbour slot the number of its segment within the series (``seg_<slot>``, 0, 1, ...:
# a new segment where the neighbour changes), inside which the smoothed gap's and relative speed's errors are
# taken as one shared offset by the standard errors.
SPEED_STD_COLUMN = "sd_v"
SEGMENT_COLUMNS: tuple[str, ...] = tuple(f"seg_{name[3:]}" for name in OBS_NAMES if name.startswith("dp_"))
# Optional (all six or none): who each neighbour slot's vehicle is, its ``vehicle_id`` ("" for a wall or nobody
# within the sensing range; ``nb_<slot>``), as rollouts and the FCD reader record them. The scene smoother
# (:mod:`character_rl.inference.scene`) pools what every vehicle's row says about the same neighbour.
NEIGHBOUR_COLUMNS: tuple[str, ...] = tuple(f"nb_{name[3:]}" for name in OBS_NAMES if name.startswith("dp_"))
# Optional, since version 2 (docs/trajectories.md): where the vehicle is and what the world's rules did, as rollouts
# record them. ``trip``: the agent's trip number (0: no trips), a vehicle id's trips being its rows of different
# trip numbers; ``lane_id`` (SUMO's, "<edge>_<index>") and ``lane_position_m`` (m, front bumper);
# ``lane_closed_right`` / ``_left`` (both or none): a change that way at this step would have been refused by a
# rule besides the safety layer's gap check (another agent's merge just ahead; on a network a junction, no lane,
# a lane off the route); ``accel_held``: SUMO realised less than the layer's command (right of way, a slower
# lane ahead); ``lane_by_world``: SUMO changed the agent's lane for its route; ``wall_right`` / ``_left`` (both or
# none): the lane has no neighbour lane that side (the road's edge, a wall in the observation). Absent: 0,
# unknown, never, and walls where the lane index is the outermost.
LANE_CLOSED_COLUMNS: tuple[str, ...] = ("lane_closed_right", "lane_closed_left")
WALL_COLUMNS: tuple[str, ...] = ("wall_right", "wall_left")
WORLD_COLUMNS: tuple[str, ...] = ("trip", "lane_id", "lane_position_m", *LANE_CLOSED_COLUMNS, "accel_held",
                                  "lane_by_world", *WALL_COLUMNS)
_WORLD_BOOLEANS = (*LANE_CLOSED_COLUMNS, "accel_held", "lane_by_world", *WALL_COLUMNS)
READABLE_VERSIONS = (1, 2)  # version 1: no WORLD_COLUMNS
TRAJECTORY_COLUMNS: tuple[str, ...] = (
    *KEY_COLUMNS,
    *OBS_PHYS_COLUMNS,
    *OBS_SCALED_COLUMNS,
    *OBSERVED_ACTION_COLUMNS,
    *COMMANDED_COLUMNS,
    "v_target_mps",
    *CHARACTER_COLUMNS,
)
# Columns that must never hold NaN; the commanded proto-actions and the true character may.
REQUIRED_VALUE_COLUMNS: tuple[str, ...] = (
    *KEY_COLUMNS,
    *OBS_PHYS_COLUMNS,
    *OBS_SCALED_COLUMNS,
    *OBSERVED_ACTION_COLUMNS,
    "v_target_mps",
)
_INT_COLUMNS = ("episode", "step", "o_k", "lane_change_observed")


@dataclass(frozen=True)
class TrajectoryMeta:
    """File-level facts of a trajectory table: time step (s), scales (m/s, m), lanes, bounds (m/s^2), C.

    ``safety`` holds the fields of the safety layer's ``SafetyConfig`` as a plain dict (None: the layer was
    off); ``source`` is one of :data:`SOURCES`; ``scenario`` is a name or a JSON-able description.
    """

    dt_s: float
    v_max_mps: float
    sensing_range_m: float
    n_lanes: int
    a_min_mps2: float
    a_max_mps2: float
    character_space: CharacterSpace = field(default_factory=CharacterSpace)
    safety: dict[str, Any] | None = None
    source: str = "rollout"
    scenario: str | dict[str, Any] = ""
    schema_version: int = SCHEMA_VERSION

    def __post_init__(self) -> None:
        for name in ("dt_s", "v_max_mps", "sensing_range_m", "a_min_mps2", "a_max_mps2", "n_lanes"):
            if not _is_number(getattr(self, name)):
                raise ValueError(f"meta.{name} must be a number, got {getattr(self, name)!r}")
        for name in ("dt_s", "v_max_mps", "sensing_range_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"meta.{name} must be > 0, got {getattr(self, name)}")
        if int(self.n_lanes) != self.n_lanes or self.n_lanes < 1:
            raise ValueError(f"meta.n_lanes must be an integer >= 1, got {self.n_lanes}")
        object.__setattr__(self, "n_lanes", int(self.n_lanes))  # 3.0 from a JSON file is 3
        if not self.a_min_mps2 < self.a_max_mps2:
            raise ValueError(f"meta.a_min_mps2 < meta.a_max_mps2 needed, got [{self.a_min_mps2}, {self.a_max_mps2}]")
        if self.source not in SOURCES:
            raise ValueError(f"meta.source must be one of {SOURCES}, got {self.source!r}")
        if self.schema_version not in READABLE_VERSIONS:
            raise ValueError(
                f"schema_version: this reader knows versions {list(READABLE_VERSIONS)}, the file has "
                f"{self.schema_version}"
            )

    def safety_config(self) -> SafetyConfig:
        """The safety layer the trajectories were driven with (disabled where ``safety`` is None)."""
        if self.safety is None:
            return SafetyConfig(enabled=False)
        try:
            return SafetyConfig(**self.safety)
        except TypeError as err:
            raise ValueError(f"meta.safety does not match SafetyConfig: {err}") from None

    def to_json(self) -> str:
        """The metadata as one line of JSON (the character space as ``{"low": [...], "high": [...]}``)."""
        raw = asdict(self)
        raw["character_space"] = {"low": list(self.character_space.low), "high": list(self.character_space.high)}
        return json.dumps(raw, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> TrajectoryMeta:
        """Inverse of :meth:`to_json`; a missing or unknown field is a ValueError naming it."""
        try:
            raw = json.loads(text)
        except json.JSONDecodeError as err:
            raise ValueError(f"trajectory metadata is not valid JSON: {err}") from None
        if not isinstance(raw, dict):
            raise ValueError("trajectory metadata must be a JSON object")
        # The version before the fields: a newer schema's new fields must not hide that it is another version.
        if "schema_version" not in raw:
            raise ValueError(f"schema_version: the file's metadata has none; this reader knows versions "
                             f"{list(READABLE_VERSIONS)}")
        if raw["schema_version"] not in READABLE_VERSIONS:
            raise ValueError(f"schema_version: this reader knows versions {list(READABLE_VERSIONS)}, the file has "
                             f"{raw['schema_version']!r}")
        known = set(cls.__dataclass_fields__)
        if unknown := sorted(set(raw) - known):
            raise ValueError(f"trajectory metadata: unknown fields {unknown}")
        required = [name for name, f in cls.__dataclass_fields__.items()
                    if f.default is MISSING and f.default_factory is MISSING]
        if missing := [name for name in required if name not in raw]:
            raise ValueError(f"trajectory metadata: missing field(s) {missing}; every file's metadata needs "
                             f"{['schema_version', *required]} (docs/trajectories.md)")
        try:
            if (space := raw.pop("character_space", None)) is not None:
                raw["character_space"] = CharacterSpace(low=tuple(space["low"]), high=tuple(space["high"]))
            return cls(**raw)
        except (TypeError, KeyError) as err:
            raise ValueError(f"trajectory metadata: {err!r}; fields are {sorted(known)}") from None


def _is_number(value: object) -> bool:
    """A finite real number (not a bool, not a string)."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool) and bool(
        np.isfinite(value))


def validate_trajectories(df: pd.DataFrame, meta: TrajectoryMeta) -> pd.DataFrame:
    """Check ``df`` against the schema and return it with the schema's columns first, in canonical dtypes.

    Raises one ValueError naming the missing column(s), the column holding a non-numeric, NaN or infinite
    value, a non-integer step or episode, an ``is_agent`` that is not a boolean, an out-of-range lane or lane
    change, a duplicated (episode, vehicle_id, step), or a lane change that is not the one to the next step's
    lane.
    """
    if missing := [c for c in TRAJECTORY_COLUMNS if c not in df.columns]:
        raise ValueError(f"trajectories: missing column(s) {missing}")
    out = df.copy()
    numeric = [c for c in TRAJECTORY_COLUMNS if c not in ("vehicle_id", "is_agent")]
    for column in numeric:
        out[column] = numeric_column(out[column], f"trajectories: column {column!r}")
    for column in REQUIRED_VALUE_COLUMNS:
        if (n_nan := int(out[column].isna().sum())) > 0:
            raise ValueError(f"trajectories: column {column!r} holds {n_nan} NaN value(s); none are allowed")
        if column in numeric and (n_inf := int(np.isinf(out[column].to_numpy(dtype=np.float64)).sum())) > 0:
            raise ValueError(f"trajectories: column {column!r} holds {n_inf} infinite value(s); none are allowed")
    _check_integer_values(out, "episode", 0)
    _check_integer_values(out, "step", 0)
    _check_integer_values(out, "o_k", 0, meta.n_lanes - 1)
    _check_integer_values(out, "lane_change_observed", -1, 1)
    out["is_agent"] = _booleans(out["is_agent"], "is_agent")
    if out.duplicated(["episode", "vehicle_id", "step"]).any():
        raise ValueError("trajectories: duplicated (episode, vehicle_id, step) rows")
    _check_lane_changes_lead(out)
    neighbours = [c for c in NEIGHBOUR_COLUMNS if c in out.columns]
    if neighbours and len(neighbours) < len(NEIGHBOUR_COLUMNS):
        missing_slots = [c for c in NEIGHBOUR_COLUMNS if c not in neighbours]
        raise ValueError(f"trajectories: the neighbour columns come all six or none; missing {missing_slots}")
    _check_world_columns(out)
    extra = [c for c in out.columns if c not in TRAJECTORY_COLUMNS]
    out = out.loc[:, [*TRAJECTORY_COLUMNS, *extra]]
    if neighbours:
        out[neighbours] = out[neighbours].fillna("").astype(str)  # CSV reads "" back as NaN
    out[list(_INT_COLUMNS)] = out[list(_INT_COLUMNS)].astype(np.int64)
    out["vehicle_id"] = out["vehicle_id"].astype(str)
    float_columns = [c for c in numeric if c not in _INT_COLUMNS]
    out[float_columns] = out[float_columns].astype(np.float64)
    return out.reset_index(drop=True)


def _check_world_columns(out: pd.DataFrame) -> None:
    """The optional :data:`WORLD_COLUMNS` present in ``out``, checked and converted in place."""
    for pair in (LANE_CLOSED_COLUMNS, WALL_COLUMNS):
        if (given := [c for c in pair if c in out.columns]) and len(given) < len(pair):
            raise ValueError(f"trajectories: the columns {list(pair)} come both or none; got {given}")
    for column in (c for c in _WORLD_BOOLEANS if c in out.columns):
        out[column] = _booleans(out[column], column)
    if "trip" in out.columns:
        out["trip"] = numeric_column(out["trip"], "trajectories: column 'trip'")
        _check_integer_values(out, "trip", 0)
        out["trip"] = out["trip"].astype(np.int64)
    if "lane_position_m" in out.columns:
        out["lane_position_m"] = numeric_column(out["lane_position_m"], "trajectories: column 'lane_position_m'")
    if "lane_id" in out.columns:
        out["lane_id"] = out["lane_id"].fillna("").astype(str)


def _check_lane_changes_lead(df: pd.DataFrame) -> None:
    """``lane_change_observed`` of step t is the lane change from step t to t + 1: wherever a vehicle also has a
    row at t + 1 (of the same trip, on the same edge where ``lane_id`` says), it must be ``o_k(t + 1) - o_k(t)``
    (clipped to one lane: the FCD reader reads a jump over two lanes as one). The lane index is exact even in
    noisy recordings, so an action column one step late (a backward difference) or early is caught here, naming
    the first row it fails on."""
    keys = ["episode", "vehicle_id", *(["trip"] if "trip" in df.columns else [])]
    ordered = df.sort_values([*keys, "step"])
    has_lanes = "lane_id" in df.columns
    columns = ["step", "o_k", *(["lane_id"] if has_lanes else [])]
    following = ordered.groupby(keys, sort=False)[columns].shift(-1)
    has_next = (following["step"] == ordered["step"] + 1).to_numpy()
    if has_lanes:  # on a network the lane index carries over only within one edge
        edge, edge_next = (lanes.astype(str).str.replace(r"_[^_]*$", "", regex=True)
                           for lanes in (ordered["lane_id"], following["lane_id"]))
        has_next = has_next & (edge == edge_next).to_numpy()
    change = np.clip(following["o_k"].to_numpy() - ordered["o_k"].to_numpy(), -1, 1)
    wrong = has_next & (ordered["lane_change_observed"].to_numpy() != change)
    if wrong.any():
        row = ordered.iloc[int(np.argmax(wrong))]
        raise ValueError(f"trajectories: column 'lane_change_observed' must be the lane change from each step to "
                         f"the next (o_k of step t + 1 minus o_k of step t): vehicle {row['vehicle_id']!r} in "
                         f"episode {int(row['episode'])} at step {int(row['step'])} has "
                         f"{int(row['lane_change_observed'])}, its lanes say {int(change[int(np.argmax(wrong))])}"
                         f"; {int(wrong.sum())} row(s) disagree")


def numeric_column(values: pd.Series, label: str) -> pd.Series:
    """``values`` as numbers (NaN stays NaN); anything else is a ValueError ``"<label> must hold numbers"``
    naming the first bad value."""
    numbers = pd.to_numeric(values, errors="coerce")
    if (bad := numbers.isna() & values.notna()).any():
        raise ValueError(f"{label} must hold numbers, got {values[bad].iloc[0]!r}")
    return numbers


_BOOLEANS = {True: True, False: False, "true": True, "false": False, "1": True, "0": False}


def _booleans(values: pd.Series, column: str) -> pd.Series:
    """``values`` as bool: bools, 0/1 or "true"/"false" (any case); anything else is a ValueError."""
    if values.dtype == bool:
        return values

    def one(value: object) -> bool:
        key = value.strip().lower() if isinstance(value, str) else value
        try:
            return _BOOLEANS[key]
        except (KeyError, TypeError):
            raise ValueError(f"trajectories: column {column!r} must hold true/false or 1/0, got {value!r}") from None

    return values.map(one).astype(bool)


def _check_integer_values(df: pd.DataFrame, column: str, low: int, high: int | None = None) -> None:
    """Every value of ``column`` an integer in [low, high] (no upper limit when ``high`` is None)."""
    values = df[column].to_numpy(dtype=np.float64)
    bad = (values != np.round(values)) | (values < low) | (values > (np.inf if high is None else high))
    if bad.any():
        limits = f"in {low}..{high}" if high is not None else f">= {low}"
        raise ValueError(f"trajectories: column {column!r} must hold integers {limits}, got {values[bad][0]:g}")


def add_observed_actions(df: pd.DataFrame, dt_s: float) -> pd.DataFrame:
    """Fill ``accel_observed_mps2`` (m/s^2) and ``lane_change_observed`` from ``o_v`` and ``o_k`` of step t + 1.

    Rows whose vehicle has no row at ``step + 1`` in the same episode are dropped (no observed action).
    """
    if not dt_s > 0:
        raise ValueError(f"dt_s must be > 0, got {dt_s}")
    keys = ["episode", "vehicle_id"]
    ordered = df.sort_values([*keys, "step"]).reset_index(drop=True)
    following = ordered.groupby(keys, sort=False)[["step", "o_v", "o_k"]].shift(-1)
    has_next = (following["step"] == ordered["step"] + 1).to_numpy()
    out = ordered.loc[has_next].copy()
    out["accel_observed_mps2"] = (following.loc[has_next, "o_v"] - out["o_v"]) / dt_s
    out["lane_change_observed"] = (following.loc[has_next, "o_k"] - out["o_k"]).astype(np.int64)
    return out.reset_index(drop=True)


STEP_TOLERANCE_S = 1e-6
"""How far a recording's time step may be from the policy's (s)."""


def check_step_length(dt_s: float, policy_step_s: float, where: str, fix: str) -> None:
    """A recording with time step ``dt_s`` observed through a policy trained with steps of ``policy_step_s``: the
    observed accelerations (speed differences over dt) are only comparable when the two agree. ``where`` names
    the recording, ``fix`` says how to make one that fits."""
    if abs(dt_s - policy_step_s) > STEP_TOLERANCE_S:
        raise ValueError(f"{where} has time steps of {dt_s:g} s, but the policy was trained with steps of "
                         f"{policy_step_s:g} s (its config.env.step_length_s): the observed accelerations would "
                         f"not be comparable; {fix}")


def check_target_velocities(v_target_mps: float | np.ndarray, v_max_mps: float, field: str,
                            vehicle_ids: list[str] | None = None) -> None:
    """Every target velocity v* (m/s) in (0, ``v_max_mps``]: the policy was trained with v* up to its speed
    scale v_max and sees v* / v_max. Otherwise a ValueError naming ``field`` and the first bad value (with its
    vehicle, from ``vehicle_ids``)."""
    values = np.atleast_1d(np.asarray(v_target_mps, dtype=np.float64))
    if (bad := ~((values > 0) & (values <= v_max_mps))).any():  # NaN is bad too
        i = int(np.argmax(bad))
        who = "got" if vehicle_ids is None else f"vehicle {vehicle_ids[i]!r} has"
        raise ValueError(f"{field}: v_target must lie in (0, {v_max_mps}] m/s (up to the policy's v_max_mps); "
                         f"{who} {float(values[i])}")


def _check_suffix(path: Path, suffixes: tuple[str, ...] = SUFFIXES, label: str = "trajectory path") -> str:
    """The lower-case suffix of ``path`` if it is one of ``suffixes``; else a ValueError naming ``label``."""
    suffix = path.suffix.lower()
    if suffix not in suffixes:
        raise ValueError(f"{label} {str(path)!r}: suffix must be one of {suffixes}, got {suffix!r}")
    return suffix


def check_output_path(path: str | os.PathLike[str], suffixes: tuple[str, ...] = SUFFIXES) -> Path:
    """``path`` if a file ending in one of ``suffixes`` (default: the trajectory files') can be written there (no
    folder in its place, no file where a folder must be, a folder that takes new files): checked before a long
    job, not after it."""
    target = Path(path)
    if target.is_dir():
        raise ValueError(f"out: {target} is a folder; give a file name ending in {' or '.join(suffixes)}")
    _check_suffix(target, suffixes, "out:")
    if blocking := next((p for p in target.parents if p.exists() and not p.is_dir()), None):
        raise ValueError(f"out: {blocking} is a file, so {target} cannot be written")
    check_writable_folder(target.parent, f"out: {target}")
    return target


def write_trajectories(df: pd.DataFrame, meta: TrajectoryMeta, path: str | os.PathLike[str]) -> Path:
    """Validate and write ``df`` with ``meta`` to ``path`` (.parquet or .csv), atomically; returns the path."""
    target = Path(path)
    suffix = _check_suffix(target)
    table = validate_trajectories(df, meta)
    with atomic_output(target) as tmp:
        if suffix == ".parquet":
            arrow = pa.Table.from_pandas(table, preserve_index=False)
            metadata = {**(arrow.schema.metadata or {}), META_KEY.encode(): meta.to_json().encode()}
            pq.write_table(arrow.replace_schema_metadata(metadata), tmp)
        else:
            with tmp.open("w", newline="") as handle:
                handle.write(f"# {META_KEY} {meta.to_json()}\n")
                table.to_csv(handle, index=False)
    return target


def read_trajectories(path: str | os.PathLike[str]) -> tuple[pd.DataFrame, TrajectoryMeta]:
    """Read and validate a trajectory file written by :func:`write_trajectories`: (table, metadata)."""
    source = Path(path)
    if _check_suffix(source) == ".parquet":
        try:
            arrow = pq.read_table(source)
        except pa.ArrowException as exc:  # not Parquet at all, or cut off (no footer)
            raise ValueError(f"{str(source)!r}: not a readable Parquet trajectory table ({exc})") from None
        raw = (arrow.schema.metadata or {}).get(META_KEY.encode())
        if raw is None:
            raise ValueError(f"{str(source)!r}: no {META_KEY!r} metadata; not a character-rl trajectory file")
        meta = _file_meta(raw.decode(), source)
        df = arrow.to_pandas()
    else:
        prefix = f"# {META_KEY} "
        try:
            with source.open(encoding="utf-8") as handle:
                first = handle.readline()
        except UnicodeDecodeError:
            raise ValueError(f"{str(source)!r}: not a text file; a CSV trajectory table starts with "
                             f"{prefix!r}") from None
        if not first.startswith(prefix):
            raise ValueError(f"{str(source)!r}: first line must start with {prefix!r}")
        meta = _file_meta(first[len(prefix) :], source)
        try:
            text_columns = {"vehicle_id": str, "lane_id": str} | dict.fromkeys(NEIGHBOUR_COLUMNS, str)
            df = pd.read_csv(source, skiprows=1, dtype=text_columns)
        # e.g. a row with more fields than the header, or nothing after the metadata line
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
            raise ValueError(f"{str(source)!r}: not a readable CSV table: {exc}") from None
        _check_last_row_complete(source, len(df.columns))
    return validate_trajectories(df, meta), meta


def _file_meta(text: str, source: Path) -> TrajectoryMeta:
    """The metadata JSON ``text`` of the file ``source``; a bad field is a ValueError naming the file."""
    try:
        return TrajectoryMeta.from_json(text)
    except ValueError as exc:
        raise ValueError(f"{str(source)!r}: {exc}") from None


_TAIL_BYTES = 1 << 16  # far more than one row of the table (~2 kB)


def _check_last_row_complete(source: Path, n_columns: int) -> None:
    """A CSV table whose last line has no line end and fewer fields than the header's ``n_columns`` was cut off
    mid-row (a copy or a write that stopped): a ValueError saying so, not the NaN the missing fields read as."""
    with source.open("rb") as handle:
        handle.seek(max(0, source.stat().st_size - _TAIL_BYTES))
        tail = handle.read()
    if not tail or tail.endswith((b"\n", b"\r")):
        return
    last = tail.splitlines()[-1].decode("utf-8", errors="replace")
    if (n_fields := len(next(csv.reader([last]), []))) < n_columns:
        raise ValueError(f"{str(source)!r}: the last row has {n_fields} of the header's {n_columns} fields and no "
                         "line end: the file is cut off (truncated); copy or write it again in full")
