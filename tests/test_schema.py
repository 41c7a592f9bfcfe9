"""The trajectory table: round trips through Parquet and CSV, validation, atomic writes."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from character_rl.env.layout import CharacterSpace
from character_rl.trajectories.schema import (
    META_KEY,
    NEIGHBOUR_COLUMNS,
    OBS_PHYS_COLUMNS,
    OBS_SCALED_COLUMNS,
    SCHEMA_VERSION,
    TRAJECTORY_COLUMNS,
    TrajectoryMeta,
    add_observed_actions,
    check_output_path,
    read_trajectories,
    write_trajectories,
)

META = TrajectoryMeta(
    dt_s=0.1,
    v_max_mps=10.0,
    sensing_range_m=300.0,
    n_lanes=3,
    a_min_mps2=-1.0,
    a_max_mps2=1.0,
    character_space=CharacterSpace(low=(0.0, 0.1, 0.1), high=(2.0, 0.5, 0.5)),
    safety={"enabled": True, "reaction_time_s": 1.0},
    source="rollout",
    scenario={"name": "ring", "lanes": 3, "circumference_m": 300.0},
)


def small_table(n_steps: int = 4) -> pd.DataFrame:
    """Two vehicles (an agent and a SUMO car, whose commanded actions and character are NaN)."""
    rng = np.random.default_rng(0)
    rows = []
    for vid, agent in (("7", True), ("flow.0", False)):
        for step in range(n_steps):
            row = {"episode": 3, "step": step, "time_s": step * 0.1, "vehicle_id": vid, "is_agent": agent}
            row |= dict(zip(OBS_PHYS_COLUMNS, rng.uniform(0, 30, 14), strict=True))
            row |= dict(zip(OBS_SCALED_COLUMNS, rng.uniform(-1, 1, 14), strict=True))
            row |= {"o_k": step % 3, "accel_observed_mps2": rng.normal(), "lane_change_observed": (1, 1, -1)[step % 3]}
            row |= {"accel_proto_commanded": rng.uniform(-1, 1) if agent else np.nan}
            row |= {"lane_proto_commanded": rng.uniform(-1, 1) if agent else np.nan, "v_target_mps": 3.5}
            row |= dict(zip(("c1", "c2", "c3"), (1.2, 0.3, 0.4) if agent else (np.nan,) * 3, strict=True))
            rows.append(row)
    return pd.DataFrame(rows).assign(lane_id=lambda d: "ring_" + d["o_k"].astype(str))  # an extra column


@pytest.mark.parametrize("suffix", [".parquet", ".csv"])
def test_round_trip_keeps_table_and_metadata(tmp_path: Path, suffix: str) -> None:
    df = small_table()
    path = write_trajectories(df, META, tmp_path / f"traj{suffix}")
    back, meta = read_trajectories(path)
    assert meta == META
    assert list(back.columns) == [*TRAJECTORY_COLUMNS, "lane_id"]
    pd.testing.assert_frame_equal(back, df[list(back.columns)], check_dtype=False, check_exact=True)
    assert back["vehicle_id"].tolist()[0] == "7"  # an id that looks like a number stays a string
    assert back["is_agent"].dtype == bool and back["o_k"].dtype == np.int64


def test_csv_starts_with_the_metadata_comment_and_reads_with_plain_pandas(tmp_path: Path) -> None:
    path = write_trajectories(small_table(), META, tmp_path / "traj.csv")
    first = path.read_text().splitlines()[0]
    assert first.startswith(f"# {META_KEY} ")
    assert json.loads(first.split(" ", 2)[2])["schema_version"] == SCHEMA_VERSION
    assert len(pd.read_csv(path, comment="#")) == 8


def test_parquet_holds_the_metadata_under_its_key(tmp_path: Path) -> None:
    path = write_trajectories(small_table(), META, tmp_path / "traj.parquet")
    stored = json.loads(pq.read_schema(path).metadata[META_KEY.encode()])
    assert stored["dt_s"] == 0.1 and stored["source"] == "rollout"
    assert stored["character_space"] == {"low": [0.0, 0.1, 0.1], "high": [2.0, 0.5, 0.5]}


def assert_nothing_written(directory: Path) -> None:
    assert list(directory.iterdir()) == []


@pytest.mark.parametrize("suffix", [".parquet", ".csv"])
def test_missing_column_is_named_and_nothing_is_written(tmp_path: Path, suffix: str) -> None:
    with pytest.raises(ValueError, match=r"missing column\(s\) \['o_dp_lS'\]"):
        write_trajectories(small_table().drop(columns="o_dp_lS"), META, tmp_path / f"traj{suffix}")
    assert_nothing_written(tmp_path)


@pytest.mark.parametrize("suffix", [".parquet", ".csv"])
def test_neighbour_columns_round_trip_with_nobody_as_an_empty_string(tmp_path: Path, suffix: str) -> None:
    df = small_table()
    for column in NEIGHBOUR_COLUMNS:
        df[column] = np.where(df["vehicle_id"] == "7", "flow.0", "")
    df.loc[0, "nb_lS"] = "12"  # a neighbour without rows of its own, whose id looks like a number
    back, _ = read_trajectories(write_trajectories(df, META, tmp_path / f"traj{suffix}"))
    pd.testing.assert_frame_equal(back[list(NEIGHBOUR_COLUMNS)], df[list(NEIGHBOUR_COLUMNS)])


def test_neighbour_columns_come_all_six_or_none(tmp_path: Path) -> None:
    df = small_table().assign(nb_lS="", nb_fS="")
    with pytest.raises(ValueError, match=r"neighbour columns come all six or none; missing \['nb_lL'"):
        write_trajectories(df, META, tmp_path / "traj.parquet")
    assert_nothing_written(tmp_path)


@pytest.mark.parametrize("column", ["o_v", "s_dv_fS", "accel_observed_mps2", "lane_change_observed"])
def test_nan_in_an_observation_or_action_column_is_named(tmp_path: Path, column: str) -> None:
    df = small_table()
    df.loc[2, column] = np.nan
    with pytest.raises(ValueError, match=f"column '{column}' holds 1 NaN"):
        write_trajectories(df, META, tmp_path / "traj.parquet")
    assert_nothing_written(tmp_path)


def test_unknown_suffix_is_named(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"suffix must be one of \('.parquet', '.csv'\), got '.json'"):
        write_trajectories(small_table(), META, tmp_path / "traj.json")
    assert_nothing_written(tmp_path)
    with pytest.raises(ValueError, match=r"got '\.txt'"):
        read_trajectories(tmp_path / "traj.txt")


def test_lane_change_outside_minus_one_one_is_rejected(tmp_path: Path) -> None:
    df = small_table()
    df.loc[0, "lane_change_observed"] = 2
    with pytest.raises(ValueError, match=r"'lane_change_observed' must hold integers in -1..1, got 2"):
        write_trajectories(df, META, tmp_path / "traj.csv")
    assert_nothing_written(tmp_path)


def test_a_lane_change_column_one_step_late_is_caught(tmp_path: Path) -> None:
    """A backward difference (o_k(t) - o_k(t - 1)) puts every change a row late: the lanes say otherwise."""
    df = small_table()
    df["lane_change_observed"] = df.groupby("vehicle_id")["lane_change_observed"].shift(1).fillna(0).astype(int)
    with pytest.raises(ValueError, match=r"'lane_change_observed' must be the lane change from each step to the next "
                                         r".*vehicle '7' in episode 3 at step 0 has 0, its lanes say 1; 4 row"):
        write_trajectories(df, META, tmp_path / "traj.csv")
    assert_nothing_written(tmp_path)


@pytest.mark.parametrize("suffix", [".parquet", ".csv"])
def test_wrong_schema_version_is_named(tmp_path: Path, suffix: str) -> None:
    path = write_trajectories(small_table(), META, tmp_path / f"traj{suffix}")
    future = META.to_json().replace(f'"schema_version": {SCHEMA_VERSION}', '"schema_version": 99')
    if suffix == ".csv":
        lines = path.read_text().splitlines(keepends=True)
        path.write_text(f"# {META_KEY} {future}\n" + "".join(lines[1:]))
    else:
        table = pq.read_table(path)
        pq.write_table(table.replace_schema_metadata({META_KEY: future}), path)
    with pytest.raises(ValueError, match=r"schema_version: this reader knows versions \[1, 2\], the file has 99"):
        read_trajectories(path)


def test_a_version_1_file_still_reads(tmp_path: Path) -> None:
    """Version 1 (before the world columns) is the same table without them: it reads as it did."""
    path = write_trajectories(small_table(), META, tmp_path / "traj.csv")
    old = META.to_json().replace(f'"schema_version": {SCHEMA_VERSION}', '"schema_version": 1')
    lines = path.read_text().splitlines(keepends=True)
    path.write_text(f"# {META_KEY} {old}\n" + "".join(lines[1:]))
    df, meta = read_trajectories(path)
    assert meta.schema_version == 1 and len(df) == len(small_table())


def test_world_columns_are_checked_and_lane_changes_are_checked_within_one_edge(tmp_path: Path) -> None:
    """On a network the lane index does not carry over edges: with ``lane_id`` the check of
    ``lane_change_observed`` skips the steps that change edge, and a new trip starts a new vehicle series."""
    df = small_table()
    vid = df["vehicle_id"].iloc[0]
    rows = df.index[(df["vehicle_id"] == vid) & (df["episode"] == df["episode"].iloc[0])][:2]
    df["lane_id"] = "e_" + df["o_k"].astype(str)
    df["trip"] = 1
    df.loc[rows[1], "o_k"] = min(int(df.loc[rows[0], "o_k"]) + 1, META.n_lanes - 1) if df.loc[rows[0], "o_k"] < \
        META.n_lanes - 1 else 0  # the lane index jumps with no lane change ...
    df.loc[rows[0], "lane_change_observed"] = 0
    with pytest.raises(ValueError, match="'lane_change_observed' must be the lane change"):
        write_trajectories(df, META, tmp_path / "a.csv")
    df.loc[rows[1], "lane_id"] = "f_" + str(int(df.loc[rows[1], "o_k"]))  # ... because it is on the next edge
    df = df.assign(lane_closed_right="true", lane_closed_left=0, accel_held=False, lane_by_world="0")
    back, _ = read_trajectories(write_trajectories(df, META, tmp_path / "b.csv"))
    assert back["lane_closed_right"].dtype == bool and back["lane_closed_right"].all()
    assert not back["lane_closed_left"].any() and not back["lane_by_world"].any()
    assert back["trip"].dtype == np.int64 and back["lane_id"].iloc[0].startswith("e_")
    with pytest.raises(ValueError, match=r"lane_closed_right', 'lane_closed_left'\] come both or none"):
        write_trajectories(df.drop(columns="lane_closed_left"), META, tmp_path / "c.csv")
    with pytest.raises(ValueError, match="column 'accel_held' must hold true/false"):
        write_trajectories(df.assign(accel_held="maybe"), META, tmp_path / "d.csv")
    with pytest.raises(ValueError, match="trip"):
        write_trajectories(df.assign(trip=-1), META, tmp_path / "e.csv")


def test_duplicated_rows_are_rejected(tmp_path: Path) -> None:
    df = small_table()
    with pytest.raises(ValueError, match=r"duplicated \(episode, vehicle_id, step\)"):
        write_trajectories(pd.concat([df, df.iloc[[0]]]), META, tmp_path / "traj.csv")
    assert_nothing_written(tmp_path)


def test_a_failed_write_leaves_the_previous_file_intact(tmp_path: Path) -> None:
    path = write_trajectories(small_table(), META, tmp_path / "traj.parquet")
    before = path.read_bytes()
    with pytest.raises(ValueError, match="missing column"):
        write_trajectories(small_table().drop(columns="c1"), META, path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["traj.parquet"]


def test_bad_metadata_is_named() -> None:
    with pytest.raises(ValueError, match=r"meta.source must be one of \('rollout', 'fcd'\)"):
        TrajectoryMeta(0.1, 10.0, 300.0, 3, -1.0, 1.0, source="sim")
    with pytest.raises(ValueError, match=r"meta\.dt_s must be > 0"):
        TrajectoryMeta(0.0, 10.0, 300.0, 3, -1.0, 1.0)
    with pytest.raises(ValueError, match=r"unknown fields \['colour'\]"):
        TrajectoryMeta.from_json(json.dumps({**json.loads(META.to_json()), "colour": "red"}))
    with pytest.raises(ValueError, match=r"trajectory metadata: .*'dt_s'"):
        TrajectoryMeta.from_json(json.dumps({"schema_version": SCHEMA_VERSION}))


def test_observed_actions_come_from_the_next_step_of_the_same_vehicle() -> None:
    df = pd.DataFrame(
        {"episode": 0, "vehicle_id": ["a", "a", "a", "b"], "step": [0, 1, 2, 0],
         "o_v": [1.0, 1.2, 1.1, 5.0], "o_k": [0, 1, 1, 2]}
    )  # fmt: skip
    out = add_observed_actions(df, dt_s=0.1)
    assert out["step"].tolist() == [0, 1]  # a's last step and b's only step have no successor
    np.testing.assert_allclose(out["accel_observed_mps2"], [2.0, -1.0])
    assert out["lane_change_observed"].tolist() == [1, 0]


@pytest.mark.parametrize(
    ("column", "value", "message"),
    [
        ("step", 1.5, r"'step' must hold integers >= 0, got 1.5"),
        ("episode", -1, r"'episode' must hold integers >= 0, got -1"),
        ("o_v", "fast", r"'o_v' must hold numbers, got 'fast'"),
        ("s_dp_lS", np.inf, r"'s_dp_lS' holds 1 infinite value\(s\)"),
        ("is_agent", "yes", r"'is_agent' must hold true/false or 1/0, got 'yes'"),
    ],
)
def test_bad_values_are_named_and_nothing_is_written(tmp_path: Path, column: str, value: object, message: str) -> None:
    df = small_table().astype({column: object})
    df.loc[1, column] = value
    with pytest.raises(ValueError, match=message):
        write_trajectories(df, META, tmp_path / "traj.csv")
    assert_nothing_written(tmp_path)


def test_is_agent_read_as_text_or_numbers_becomes_bool(tmp_path: Path) -> None:
    df = small_table()
    for values in (df["is_agent"].map({True: "True", False: "false"}), df["is_agent"].astype(int)):
        back, _ = read_trajectories(write_trajectories(df.assign(is_agent=values), META, tmp_path / "traj.csv"))
        assert back["is_agent"].dtype == bool and back["is_agent"].tolist() == df["is_agent"].tolist()


def test_metadata_numbers_are_checked_and_whole_lane_counts_become_int() -> None:
    assert TrajectoryMeta.from_json(META.to_json().replace('"n_lanes": 3', '"n_lanes": 3.0')).n_lanes == 3
    assert isinstance(TrajectoryMeta.from_json(META.to_json().replace('"n_lanes": 3', '"n_lanes": 3.0')).n_lanes, int)
    with pytest.raises(ValueError, match=r"meta.n_lanes must be a number, got 'three'"):
        TrajectoryMeta.from_json(META.to_json().replace('"n_lanes": 3', '"n_lanes": "three"'))


def test_written_files_get_the_permissions_of_a_new_file(tmp_path: Path) -> None:
    import os

    mask = os.umask(0o022)
    try:
        path = write_trajectories(small_table(), META, tmp_path / "sub" / "traj.csv")  # the folder is created
    finally:
        os.umask(mask)
    assert oct(path.stat().st_mode & 0o777) == oct(0o644)


def test_metadata_without_a_schema_version_says_so() -> None:
    raw = json.loads(META.to_json())
    del raw["schema_version"]
    with pytest.raises(ValueError, match=r"schema_version: the file's metadata has none; this reader knows versions "
                                         r"\[1, 2\]"):
        TrajectoryMeta.from_json(json.dumps(raw))


@pytest.mark.parametrize("drop", [["n_lanes"], ["dt_s", "n_lanes"]])
def test_metadata_missing_a_required_field_names_it_and_the_required_ones(tmp_path: Path, drop: list[str]) -> None:
    path = write_trajectories(small_table(), META, tmp_path / "traj.csv")
    first, rest = path.read_text().split("\n", 1)
    raw = json.loads(first.split(" ", 2)[2])
    for name in drop:
        del raw[name]
    path.write_text(f"# {META_KEY} {json.dumps(raw)}\n{rest}")
    needs = ["schema_version", "dt_s", "v_max_mps", "sensing_range_m", "n_lanes", "a_min_mps2", "a_max_mps2"]
    with pytest.raises(ValueError) as caught:
        read_trajectories(path)
    assert str(caught.value) == (f"{str(path)!r}: trajectory metadata: missing field(s) {drop}; every file's metadata "
                                 f"needs {needs} (docs/trajectories.md)")


@pytest.mark.parametrize("damage", ["cut", "junk", "empty"])
def test_a_parquet_file_that_is_not_one_is_named_as_such(tmp_path: Path, damage: str) -> None:
    path = write_trajectories(small_table(), META, tmp_path / "traj.parquet")
    data = path.read_bytes()
    path.write_bytes({"cut": data[: len(data) // 2], "junk": b"not parquet at all", "empty": b""}[damage])
    with pytest.raises(ValueError, match=rf"^{re.escape(repr(str(path)))}: not a readable Parquet trajectory table \("):
        read_trajectories(path)


def test_a_csv_cut_off_mid_row_is_called_truncated(tmp_path: Path) -> None:
    path = write_trajectories(small_table(), META, tmp_path / "traj.csv")
    text = path.read_text()
    last = text.rstrip("\n").rsplit("\n", 1)[1]
    path.write_text(text[: len(text) - 1 - len(last) // 2])  # half of the last row, without its line end
    n_columns = len(TRAJECTORY_COLUMNS) + 1  # and the extra lane_id
    n_fields = len(last[: len(last) - len(last) // 2].split(","))
    with pytest.raises(ValueError, match=rf"the last row has {n_fields} of the header's {n_columns} fields and no "
                                         r"line end: the file is cut off \(truncated\)"):
        read_trajectories(path)
    path.write_text(text.rstrip("\n"))  # a whole last row without a line end is a complete file
    assert len(read_trajectories(path)[0]) == len(small_table())


def test_a_binary_file_named_csv_is_named_as_not_text(tmp_path: Path) -> None:
    path = tmp_path / "traj.csv"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    with pytest.raises(ValueError, match=r"traj.csv': not a text file; a CSV trajectory table starts with "
                                         r"'# character-rl-trajectories '"):
        read_trajectories(path)


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux's /proc, a folder that takes no files")
@pytest.mark.parametrize("name", ["t.parquet", "new/t.csv"])
def test_an_output_path_in_a_folder_that_takes_no_files_is_refused_up_front(name: str) -> None:
    target = Path("/proc") / name
    with pytest.raises(ValueError, match=rf"^out: {re.escape(str(target))}: cannot write into the folder /proc \("):
        check_output_path(target)


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root writes into read-only folders")
def test_an_output_path_in_a_read_only_folder_is_refused_up_front(tmp_path: Path) -> None:
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        with pytest.raises(ValueError, match=r"cannot write into the folder .*ro \(Permission denied\)"):
            check_output_path(folder / "t.csv")
        assert list(folder.iterdir()) == []
    finally:
        folder.chmod(0o700)
