"""Recorded trajectories: a long table, one row per (episode, vehicle, step), versioned (docs/trajectories.md).

A row holds what an observer of one vehicle sees at step ``t`` and what it did between ``t`` and ``t + 1``:

* keys: ``episode, step, time_s, vehicle_id, is_agent``;
* the 14 observation values in physical units ``o_<name>`` (m/s and metres, ``o_k`` the integer lane) and
  the same 14 scaled to [-1, 1] as the policy saw them, ``s_<name>`` (names from ``layout.OBS_NAMES``);
* the observed action: ``accel_observed_mps2 = (v_{t+1} - v_t) / dt`` and
  ``lane_change_observed = k_{t+1} - k_t`` in {-1, 0, +1};
* the commanded proto-actions ``accel_proto_commanded, lane_proto_commanded`` in [-1, 1] (NaN for
  SUMO-driven vehicles), the target velocity ``v_target_mps`` and the true character ``c1, c2, c3`` (NaN
  when unknown).

A vehicle's last step has no successor and therefore no row. File-level facts live in
:class:`TrajectoryMeta`: Parquet key-value metadata under :data:`META_KEY`, or for CSV a first line
``# character-rl-trajectories {json}``. Extra columns are kept after the schema's own.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from character_rl.env.layout import OBS_NAMES, CharacterSpace
from character_rl.env.safety import SafetyConfig

SCHEMA_VERSION = 1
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
        for name in ("dt_s", "v_max_mps", "sensing_range_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"meta.{name} must be > 0, got {getattr(self, name)}")
        if int(self.n_lanes) != self.n_lanes or self.n_lanes < 1:
            raise ValueError(f"meta.n_lanes must be an integer >= 1, got {self.n_lanes}")
        if not self.a_min_mps2 < self.a_max_mps2:
            raise ValueError(f"meta.a_min_mps2 < meta.a_max_mps2 needed, got [{self.a_min_mps2}, {self.a_max_mps2}]")
        if self.source not in SOURCES:
            raise ValueError(f"meta.source must be one of {SOURCES}, got {self.source!r}")
        if self.schema_version != SCHEMA_VERSION:
            raise ValueError(
                f"schema_version: this reader knows version {SCHEMA_VERSION}, the file has {self.schema_version}"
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
        if raw.get("schema_version") != SCHEMA_VERSION:
            raise ValueError(
                f"schema_version: this reader knows version {SCHEMA_VERSION}, "
                f"the file has {raw.get('schema_version')!r}"
            )
        known = set(cls.__dataclass_fields__)
        if unknown := sorted(set(raw) - known):
            raise ValueError(f"trajectory metadata: unknown fields {unknown}")
        try:
            if (space := raw.pop("character_space", None)) is not None:
                raw["character_space"] = CharacterSpace(low=tuple(space["low"]), high=tuple(space["high"]))
            return cls(**raw)
        except (TypeError, KeyError) as err:
            raise ValueError(f"trajectory metadata: {err!r}; fields are {sorted(known)}") from None


def validate_trajectories(df: pd.DataFrame, meta: TrajectoryMeta) -> pd.DataFrame:
    """Check ``df`` against the schema and return it with the schema's columns first, in canonical dtypes.

    Raises one ValueError naming the missing column(s), the column holding NaN, an out-of-range lane or
    lane change, or a duplicated (episode, vehicle_id, step).
    """
    if missing := [c for c in TRAJECTORY_COLUMNS if c not in df.columns]:
        raise ValueError(f"trajectories: missing column(s) {missing}")
    for column in REQUIRED_VALUE_COLUMNS:
        if (n_nan := int(df[column].isna().sum())) > 0:
            raise ValueError(f"trajectories: column {column!r} holds {n_nan} NaN value(s); none are allowed")
    _check_integer_values(df, "o_k", range(meta.n_lanes))
    _check_integer_values(df, "lane_change_observed", range(-1, 2))
    if df.duplicated(["episode", "vehicle_id", "step"]).any():
        raise ValueError("trajectories: duplicated (episode, vehicle_id, step) rows")
    neighbours = [c for c in NEIGHBOUR_COLUMNS if c in df.columns]
    if neighbours and len(neighbours) < len(NEIGHBOUR_COLUMNS):
        missing_slots = [c for c in NEIGHBOUR_COLUMNS if c not in neighbours]
        raise ValueError(f"trajectories: the neighbour columns come all six or none; missing {missing_slots}")
    extra = [c for c in df.columns if c not in TRAJECTORY_COLUMNS]
    out = df.loc[:, [*TRAJECTORY_COLUMNS, *extra]].copy()
    if neighbours:
        out[neighbours] = out[neighbours].fillna("").astype(str)  # CSV reads "" back as NaN
    out[list(_INT_COLUMNS)] = out[list(_INT_COLUMNS)].astype(np.int64)
    out["vehicle_id"] = out["vehicle_id"].astype(str)
    out["is_agent"] = out["is_agent"].astype(bool)
    float_columns = [c for c in TRAJECTORY_COLUMNS if c not in (*_INT_COLUMNS, "vehicle_id", "is_agent")]
    out[float_columns] = out[float_columns].astype(np.float64)
    return out.reset_index(drop=True)


def _check_integer_values(df: pd.DataFrame, column: str, allowed: range) -> None:
    values = df[column].to_numpy(dtype=np.float64)
    bad = (values != np.round(values)) | (values < allowed.start) | (values > allowed.stop - 1)
    if bad.any():
        raise ValueError(
            f"trajectories: column {column!r} must hold integers in {allowed.start}..{allowed.stop - 1}, "
            f"got {values[bad][0]:g}"
        )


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


def _check_suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise ValueError(f"trajectory path {str(path)!r}: suffix must be one of {SUFFIXES}, got {suffix!r}")
    return suffix


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success move it onto ``path``, on error delete it."""
    target = Path(path)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)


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
        arrow = pq.read_table(source)
        raw = (arrow.schema.metadata or {}).get(META_KEY.encode())
        if raw is None:
            raise ValueError(f"{str(source)!r}: no {META_KEY!r} metadata; not a character-rl trajectory file")
        meta = TrajectoryMeta.from_json(raw.decode())
        df = arrow.to_pandas()
    else:
        with source.open() as handle:
            first = handle.readline()
        prefix = f"# {META_KEY} "
        if not first.startswith(prefix):
            raise ValueError(f"{str(source)!r}: first line must start with {prefix!r}")
        meta = TrajectoryMeta.from_json(first[len(prefix) :])
        df = pd.read_csv(source, skiprows=1, dtype={"vehicle_id": str} | dict.fromkeys(NEIGHBOUR_COLUMNS, str))
    return validate_trajectories(df, meta), meta
