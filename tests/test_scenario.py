"""Scenario generation with netconvert: geometry read back with sumolib, files, and bad parameters."""

from __future__ import annotations

import json
import os
import re
import stat
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import sumolib

from character_rl.cli import main
from character_rl.env.config import EnvConfig
from character_rl.env.core import RingTraffic
from character_rl.scenario import load
from character_rl.scenario.population import (
    AgentGroup,
    BackgroundGroup,
    Population,
    check_ring_capacity,
    place_on_ring,
)
from character_rl.scenario.ring import RingGeometry, RingScenario, RingSpec, build_ring
from character_rl.scenario.roundabout import RoundaboutSpec, build_roundabout
from character_rl.sim.binaries import sumo_binary
from character_rl.sim.vtype import VehicleType
from character_rl.trajectories.fcd import read_fcd


@pytest.mark.parametrize(("lanes", "length"), [(3, 300.0), (2, 500.0), (1, 120.0)])
def test_ring_circumference_and_lane_count_match_the_request(tmp_path: Path, lanes: int, length: float) -> None:
    out = build_ring(RingSpec(lanes=lanes, length_m=length, vehicles=5), tmp_path / "ring")
    net = sumolib.net.readNet(str(out / "ring.net.xml"))
    edges = [e for e in net.getEdges() if not e.getID().startswith(":")]
    assert abs(sum(e.getLength() for e in edges) - length) / length < 0.01
    assert {e.getLaneNumber() for e in edges} == {lanes}
    geometry = RingGeometry.from_net(out / "ring.net.xml")
    assert geometry.n_lanes == lanes and len(geometry.edges) == 4


def test_ring_edges_are_arcs_and_have_no_u_turns(default_scenario: Path) -> None:
    root = ET.parse(default_scenario / "ring.net.xml").getroot()
    connections = root.findall("connection")
    assert connections and all(c.get("dir") == "s" for c in connections)
    shapes = [e.find("lane").get("shape") for e in root.findall("edge") if not e.get("id").startswith(":")]
    assert all(len(s.split()) > 20 for s in shapes), "arc-shaped edges need many shape points"


def test_ring_routes_loop_forever(default_scenario: Path) -> None:
    routes = ET.parse(default_scenario / "ring.rou.xml").getroot().findall("route")
    assert len(routes) == 4 and all(int(r.get("repeat")) >= 100 for r in routes)


def _strip_generated(text: str) -> str:
    return re.sub(r"<!--.*?-->", "", text, flags=re.S)


def test_shipped_default_scenario_is_what_the_command_makes(tmp_path: Path, default_scenario: Path) -> None:
    record = json.loads((default_scenario / "scenario.json").read_text())
    argv = record["command"].split()[1:]
    argv[argv.index("--out") + 1] = str(tmp_path / "rebuilt")
    assert main(argv) == 0
    for name in record["files"].values():
        shipped = _strip_generated((default_scenario / name).read_text())
        rebuilt = _strip_generated((tmp_path / "rebuilt" / name).read_text())
        assert shipped == rebuilt, name
    again = json.loads((tmp_path / "rebuilt" / "scenario.json").read_text())
    assert {k: v for k, v in again.items() if k != "command"} == {k: v for k, v in record.items() if k != "command"}


def test_a_spec_with_fields_the_cli_lacks_records_the_library_call_that_rebuilds_it(tmp_path: Path) -> None:
    import shlex
    import subprocess
    import sys

    spec = RingSpec(n_edges=6, arc_points=8, length_m=250.0)
    record = json.loads((build_ring(spec, tmp_path / "six") / "scenario.json").read_text())
    argv = shlex.split(record["command"])
    assert argv[:2] == ["python", "-c"] and "RingSpec(lanes=3, length_m=250.0" in argv[2]
    subprocess.run([sys.executable, "-c", argv[2].replace(str(tmp_path / "six"), str(tmp_path / "again"))],
                   check=True)
    for name in record["files"].values():
        assert _strip_generated((tmp_path / "six" / name).read_text()) == _strip_generated(
            (tmp_path / "again" / name).read_text()), name
    assert json.loads((build_ring(RingSpec(), tmp_path / "plain") / "scenario.json").read_text())[
        "command"].startswith("character-rl scenario ring --lanes 3")
    rb = json.loads((build_roundabout(RoundaboutSpec(duration_s=60.0), tmp_path / "rb") / "scenario.json").read_text())
    assert "build_roundabout(RoundaboutSpec(" in rb["command"] and "duration_s=60.0" in rb["command"]


def test_roundabout_has_sumo_roundabout_element(tmp_path: Path) -> None:
    out = build_roundabout(RoundaboutSpec(arms=4), tmp_path / "rb")
    root = ET.parse(out / "roundabout.net.xml").getroot()
    (element,) = root.findall("roundabout")
    assert len(element.get("nodes").split()) == 4
    flows = ET.parse(out / "roundabout.rou.xml").getroot().findall("flow")
    assert len(flows) == 12
    assert json.loads((out / "scenario.json").read_text())["params"]["kind"] == "roundabout"


def _run_sumocfg(folder: Path, out: Path, *extra: str) -> None:
    """Run the `sumo` binary on the folder's .sumocfg for 10 s of sim with FCD output to ``out``/f.xml."""
    cfg = json.loads((folder / "scenario.json").read_text())["files"]["sumocfg"]
    proc = subprocess.run([sumo_binary("sumo"), "-c", str(folder / cfg), "--end", "10",
                           "--fcd-output", str(out / "f.xml"), *extra], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr


def test_the_generated_ring_sumocfg_runs_in_sumo_and_its_fcd_reads_back(tmp_path: Path) -> None:
    """The README tour: `sumo -c ring.sumocfg --fcd-output ...`, then the FCD reader finds the ring's 5 cars."""
    ring = build_ring(RingSpec(lanes=2, length_m=200.0, vehicles=5), tmp_path / "ring")
    _run_sumocfg(ring, tmp_path)
    df, meta = read_fcd(tmp_path / "f.xml", ring / "ring.net.xml")
    assert sorted(df["vehicle_id"].unique()) == [f"agent_{i}" for i in range(5)]
    # 100 FCD steps (0.0 .. 9.9 s at the .sumocfg's 0.1 s); the last is only the state after step 98
    assert meta.dt_s == pytest.approx(0.1) and meta.n_lanes == 2
    assert df["step"].nunique() == 99 and len(df) == 5 * 99
    assert df["time_s"].min() == 0.0 and df["time_s"].max() == pytest.approx(9.8)


def test_the_generated_roundabout_sumocfg_runs_in_sumo(tmp_path: Path) -> None:
    """Its flows insert cars on the arms; the FCD holds every car SUMO inserted, which the FCD reader reads on the
    roundabout's lane graph (the ring's reader refuses the net)."""
    rb = build_roundabout(RoundaboutSpec(demand_vph=1800.0), tmp_path / "rb")
    _run_sumocfg(rb, tmp_path, "--statistic-output", str(tmp_path / "stats.xml"))
    counts = ET.parse(tmp_path / "stats.xml").getroot().find("vehicles")
    assert counts is not None
    inserted = int(counts.get("inserted", "0"))
    steps = ET.parse(tmp_path / "f.xml").getroot().findall("timestep")
    ids = {v.get("id") for step in steps for v in step.iter("vehicle")}
    assert len(steps) == 100 and inserted > 0 and len(ids) == inserted
    flows = {f"f{a}_{b}" for a in range(4) for b in range(4) if a != b}
    assert {vid.rsplit(".", 1)[0] for vid in ids} <= flows
    with pytest.raises(ValueError, match="is not a ring"):
        RingScenario.from_net(rb / "roundabout.net.xml")
    df, meta = read_fcd(tmp_path / "f.xml", rb / "roundabout.net.xml", EnvConfig(scenario=str(rb)))
    assert meta.source == "fcd" and meta.n_lanes == 2 and set(df["vehicle_id"]) <= ids
    assert df["lane_id"].str.startswith("in").all()  # 10 s: every car still on its entry arm


def test_placement_has_no_overlaps_and_respects_lane_restrictions() -> None:
    pop = Population(background=(BackgroundGroup(count=8, lanes=(0,)),))
    p = place_on_ring(pop, 300.0, 3, np.random.default_rng(3))
    assert len(p.vehicle_ids) == 29
    assert np.all(p.lane[21:] == 0)
    for lane in range(3):
        pos = np.sort(p.position_m[p.lane == lane])
        gaps = np.diff(np.concatenate([pos, pos[:1] + 300.0]))
        assert np.all(gaps >= 7.5)


def test_a_population_too_big_for_the_ring_or_for_its_lanes_is_named_before_placement() -> None:
    with pytest.raises(ValueError, match=r"vehicles: .* holds at most 105 vehicles .* has 130 \(21 learning agents "
                                         r"\+ 109 SUMO cars\)"):
        check_ring_capacity(Population(background=(BackgroundGroup(count=109),)), 300.0, 3)
    kept = Population(background=(BackgroundGroup(count=30, lanes=(0,)), BackgroundGroup(count=5, lanes=(0, 1))))
    with pytest.raises(ValueError, match=r"background: 30 SUMO cars are kept to lanes \[0\], which hold at most 23"):
        check_ring_capacity(kept, 200.0, 3)
    check_ring_capacity(kept, 300.0, 3)  # 35 per lane: room for all


def test_overlapping_lane_restrictions_are_placed_whenever_they_fit() -> None:
    """15 cars on lanes (0, 1) and 15 on (1, 2), 10 places per lane: they fit only with 5 of each on lane 1."""
    pop = Population(agents=(AgentGroup(0),), background=(BackgroundGroup(15, lanes=(0, 1)),
                                                           BackgroundGroup(15, lanes=(1, 2))))
    for seed in range(200):
        placed = place_on_ring(pop, 90.0, 3, np.random.default_rng(seed))
        assert np.bincount(placed.lane, minlength=3).tolist() == [10, 10, 10]
        assert set(placed.lane[:15]) <= {0, 1} and set(placed.lane[15:]) <= {1, 2}
    # On 4 lanes, 20 + 20 such cars need lanes 0-2 (30 places): the union of the two restrictions is named.
    wide = Population(agents=(AgentGroup(0),), background=(BackgroundGroup(20, lanes=(0, 1)),
                                                            BackgroundGroup(20, lanes=(1, 2))))
    with pytest.raises(ValueError, match=r"background: 40 SUMO cars are kept to lanes \[0, 1, 2\], which hold at most "
                                         r"30"):
        check_ring_capacity(wide, 90.0, 4)


def test_placement_is_seeded() -> None:
    pop = Population()
    a = place_on_ring(pop, 300.0, 3, np.random.default_rng(1))
    b = place_on_ring(pop, 300.0, 3, np.random.default_rng(1))
    c = place_on_ring(pop, 300.0, 3, np.random.default_rng(2))
    assert np.array_equal(a.position_m, b.position_m) and not np.array_equal(a.position_m, c.position_m)


BAD = [
    (["ring", "--lanes", "0"], "lanes"),
    (["ring", "--lanes", "7"], "lanes"),
    (["ring", "--length", "-5"], "length"),
    (["ring", "--length", "50"], "vehicles"),
    (["ring", "--vehicles", "1000"], "vehicles"),
    (["roundabout", "--arms", "9"], "arms"),
    (["roundabout", "--arms", "-1"], "arms"),
    (["roundabout", "--radius", "0"], "radius"),
    (["roundabout", "--arm-length", "0"], "arm_length"),
    (["roundabout", "--lanes", "7"], "lanes"),
    (["roundabout", "--arm-lanes", "3"], "arm_lanes"),  # more than the ring's 2 lanes
    (["roundabout", "--demand", "-1"], "demand"),
    (["roundabout", "--seed", "2147483648"], "seed"),  # more than SUMO's int
]  # the roundabout's bad values with their exact messages: tests/test_roundabout_inputs.py


@pytest.mark.parametrize(("args", "field"), BAD)
def test_bad_parameters_give_one_clear_error_and_no_output(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], field: str
) -> None:
    out = tmp_path / "out"
    assert main(["scenario", *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {field}:")
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_unwritable_directory_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert main(["scenario", "ring", "--out", str(blocker / "ring")]) == 2
    assert capsys.readouterr().err.startswith("error: out:")


def test_config_values_sumo_would_reject_late_are_named_early() -> None:
    from character_rl.scenario.ring import RingSpec

    with pytest.raises(ValueError, match=r"vtype slow: color must be three numbers in \[0, 1\] as 'r,g,b'.*'red'"):
        VehicleType(id="slow", color="red")
    with pytest.raises(ValueError, match=r"backend: must be one of 'auto', 'libsumo', 'traci', 'subprocess', "
                                         r"got 'foo'"):
        EnvConfig(backend="foo")
    with pytest.raises(ValueError, match=r"length: must be a finite number > 0, got inf"):
        RingSpec(length_m=float("inf"))


def test_a_folder_with_other_files_is_not_replaced_by_a_scenario(tmp_path: Path) -> None:
    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "notes.txt").write_text("keep me")
    assert main(["scenario", "ring", "--out", str(precious)]) == 2
    assert (precious / "notes.txt").read_text() == "keep me"
    assert main(["scenario", "roundabout", "--demand", "inf", "--out", str(tmp_path / "rb")]) == 2  # SUMO hung
    assert not (tmp_path / "rb").exists()


def test_broken_scenario_files_are_one_clear_error(tmp_path: Path, default_scenario: Path) -> None:
    import shutil

    from character_rl.scenario.files import read_scenario
    from character_rl.sim.session import SumoSession

    broken = tmp_path / "broken"
    shutil.copytree(default_scenario, broken)
    record = read_scenario(broken)
    files = record["files"]
    without_routes = {**record, "files": {k: v for k, v in files.items() if k != "routes"}}
    (broken / "scenario.json").write_text(json.dumps(without_routes))
    with pytest.raises(ValueError, match=r"scenario.json names no routes file under 'files'"):
        RingTraffic(EnvConfig(scenario=str(broken)))
    (broken / "scenario.json").write_text("{}")
    with pytest.raises(ValueError, match=r"is not a scenario record \(needs 'params' and 'files' with 'net'\)"):
        read_scenario(broken)
    (broken / files["routes"]).write_text('<routes><vehicle id="a" route="nope" depart="0"/></routes>\n')
    with pytest.raises(ValueError, match=r"SUMO could not load .* The route 'nope' for vehicle 'a' is not known"):
        SumoSession(broken / files["net"], [broken / files["routes"]]).start()
    with SumoSession(default_scenario / files["net"], [default_scenario / files["routes"]]) as sim:
        sim.step()  # the failed start left libsumo free for the next session
    from character_rl.scenario.ring import RingGeometry

    (broken / files["net"]).write_text("<net>\n")
    with pytest.raises(ValueError, match=r"is not a SUMO network"):
        RingGeometry.from_net(broken / files["net"])
    with pytest.raises(ValueError, match=r"net: file not found"):
        RingGeometry.from_net(broken / "missing.net.xml")


def test_a_scenario_folder_gets_the_mode_of_a_new_folder_not_a_private_one(tmp_path: Path) -> None:
    out = tmp_path / "x" / "my_ring"
    old = os.umask(0o027)
    try:
        assert main(["scenario", "ring", "--vehicles", "5", "--out", str(out)]) == 0
        assert stat.S_IMODE(out.stat().st_mode) == 0o750  # 0777 less the umask, as mkdir makes it
        os.umask(0o022)
        assert main(["scenario", "ring", "--vehicles", "5", "--out", str(out)]) == 0  # replaced
    finally:
        os.umask(old)
    assert stat.S_IMODE(out.stat().st_mode) == 0o755
    assert not [p for p in out.parent.iterdir() if p != out]  # no temporary folder left beside it


def _hand_made_ring(lanes: int = 3, length_m: float = 300.0, speed_limit_mps: float = 10.0) -> RingScenario:
    """A ring scenario made by hand, without files: one edge of ``length_m``."""
    geometry = RingGeometry(("e0",), {"e0": 0.0}, {"e0": length_m}, length_m, lanes, speed_limit_mps)
    return RingScenario(Path("hand/made"), Path("hand/made/ring.net.xml"), (), None, geometry)


def test_load_reads_a_ring_folder_into_its_files_and_geometry(default_scenario: Path) -> None:
    ring = load(default_scenario)
    assert isinstance(ring, RingScenario) and ring.path == default_scenario and load(None) == load("") == ring
    assert ring.net == default_scenario / "ring.net.xml" and ring.sumocfg == default_scenario / "ring.sumocfg"
    assert ring.route_files == (default_scenario / "ring.rou.xml",)  # the vTypes and routes, not the vehicles
    assert ring.geometry == RingGeometry.from_net(ring.net) and ring.geometry.n_lanes == 3
    ring.check(EnvConfig())  # the default env drives the default ring
    bare = RingScenario.from_net(ring.net)
    assert bare.path == bare.net == ring.net and bare.route_files == () and bare.geometry == ring.geometry


def test_load_refuses_what_is_not_a_ring_scenario_in_one_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError) as info:
        load(tmp_path)
    assert str(info.value) == (f"scenario: {tmp_path} has no scenario.json; make one with `character-rl scenario "
                               "ring ...`")
    (tmp_path / "scenario.json").write_text(json.dumps({"params": {"kind": "hill"}, "files": {"net": "x"}}))
    with pytest.raises(ValueError) as info:
        load(tmp_path)
    assert str(info.value) == f"scenario: the env drives ring and roundabout scenarios; {tmp_path} is a hill"
    (tmp_path / "scenario.json").write_text(json.dumps({"params": {"kind": "roundabout"}, "files": {"net": "x"}}))
    with pytest.raises(ValueError, match=r"^net: file not found: .*x$"):
        load(tmp_path)
    (tmp_path / "scenario.json").write_text(json.dumps({"params": {"kind": "ring"}, "files": {"net": "x"}}))
    with pytest.raises(ValueError) as info:
        load(tmp_path)
    assert str(info.value).startswith(f"scenario: {tmp_path}'s scenario.json names no routes file under 'files'")
    (tmp_path / "scenario.json").write_text(json.dumps({"params": {"kind": "ring"},
                                                        "files": {"net": "x.net.xml", "routes": "x.rou.xml"}}))
    with pytest.raises(ValueError, match=r"^net: file not found: .*x\.net\.xml$"):
        load(tmp_path)


def _check_error(ring: RingScenario, env: EnvConfig, given_as: str | None = None, **parts: bool) -> str:
    """The one line of the ValueError ``ring.check`` raises."""
    with pytest.raises(ValueError) as info:
        ring.check(env, given_as, **parts)
    assert "\n" not in str(info.value)
    return str(info.value)


def test_check_names_the_speed_limit_the_env_needs_in_the_envs_or_the_policys_terms() -> None:
    fast = _hand_made_ring(speed_limit_mps=13.9)
    assert _check_error(fast, EnvConfig()) == (
        "v_max_mps: must be the speed limit of the scenario hand/made (13.9 m/s; it scales the speed inputs and bounds "
        "the agents), got 10; or build a ring with --speed-limit 10")
    assert _check_error(fast, EnvConfig(), "fcd", traffic=False) == (
        "fcd: hand/made has a speed limit of 13.9 m/s, but the policy was trained with v_max = 10 m/s (its "
        "config.env.v_max_mps, the scale of its speed inputs and the cap of every speed); build the ring with "
        "character-rl scenario ring --speed-limit 10")
    _hand_made_ring(speed_limit_mps=10.0 + 1e-7).check(EnvConfig())  # within 1e-6 m/s is the same limit


def test_check_names_a_background_lane_the_ring_lacks_and_the_lanes_it_would_need() -> None:
    narrow = _hand_made_ring(lanes=2)
    env = EnvConfig(n_agents=3, background=(BackgroundGroup(2), BackgroundGroup(4, lanes=(1, 3))))
    assert _check_error(narrow, env) == "background[1].lanes: lane 3 outside 0..1"
    assert _check_error(narrow, env, "--scenario", agents=False) == (
        "--scenario: hand/made has 2 lane(s), 0..1; the policy was trained with background traffic on lane 3 "
        "(background[1].lanes = [1, 3], 4 SUMO car(s), in its config.env): drive it on a ring with at least 4 lanes "
        "(character-rl scenario ring --lanes 4), or use a policy trained without background traffic there")
    narrow.check(env, "fcd", traffic=False)  # FCD: the file's vehicles, not the env's traffic


def test_check_names_the_rings_capacity_and_the_vehicles_it_was_asked_to_hold() -> None:
    short = _hand_made_ring(lanes=2, length_m=40.0)  # 4 cars of 8.5 m a lane
    env = EnvConfig(n_agents=6, background=(BackgroundGroup(3),))
    assert _check_error(short, env) == (
        "vehicles: a 40 m ring with 2 lane(s) holds at most 8 vehicles (8.5 m each), but the population has 9 (6 "
        "learning agents + 3 SUMO cars); use fewer vehicles or a longer ring")
    assert _check_error(short, env, "--scenario") == (
        "--scenario: hand/made cannot hold 6 learning agent(s) beside the policy's 3 SUMO car(s) (vehicles: a 40 m "
        "ring with 2 lane(s) holds at most 8 vehicles (8.5 m each), but the population has 9 (6 learning agents + 3 "
        "SUMO cars); use fewer vehicles or a longer ring)")
    short.check(env, "--scenario", agents=False)  # the agents' count is not final yet
    kept = EnvConfig(n_agents=1, background=(BackgroundGroup(5, lanes=(0,)),))
    assert _check_error(short, kept) == (
        "background: 5 SUMO cars are kept to lanes [0], which hold at most 4 on a 40 m ring (8.5 m each); use fewer "
        "cars there or allow them more lanes")
