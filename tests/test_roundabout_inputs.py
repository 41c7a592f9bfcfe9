"""The roundabout's inputs on real netconvert and SUMO: arms with two lanes each way (built by the CLI, recorded,
read back and driven), and one clear error per bad value of ``character-rl scenario roundabout`` and of the env's
roundabout inputs, each naming its field and the allowed values, with no partial output.

Two scenarios are built once per module: ``wide`` (``--lanes 2 --arm-lanes 2``) and ``narrow`` (the defaults).
"""

from __future__ import annotations

import json
import re
import shlex
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import sumolib

from character_rl.cli import main
from character_rl.env import EnvConfig, RoundaboutParallelEnv
from character_rl.env.network import NetworkTraffic, make_traffic
from character_rl.scenario import load
from character_rl.scenario.population import BackgroundGroup, min_spacing_m
from character_rl.scenario.roundabout import MAX_LAPS, RoundaboutScenario, RoundaboutSpec, build_roundabout

RANGE_M = 50.0  # sensing range of the driven runs (m): keeps the lane-graph search cheap


def _build(out: Path, *options: str) -> Path:
    assert main(["scenario", "roundabout", *options, "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def wide(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _build(tmp_path_factory.mktemp("wide") / "rb", "--lanes", "2", "--arm-lanes", "2")


@pytest.fixture(scope="module")
def narrow(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _build(tmp_path_factory.mktemp("narrow") / "rb")


def _scenario(folder: Path) -> RoundaboutScenario:
    scenario = load(folder)
    assert isinstance(scenario, RoundaboutScenario)
    return scenario


def _config(folder: Path, **fields: object) -> EnvConfig:
    return EnvConfig(scenario=str(folder), sensing_range_m=RANGE_M, **fields)  # type: ignore[arg-type]


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def _strip_generated(text: str) -> str:
    return re.sub(r"<!--.*?-->", "", text, flags=re.S)


# ---- arms with several lanes ---------------------------------------------------------------------------------


def test_two_lane_arms_are_built_recorded_and_read_back(wide: Path) -> None:
    net = sumolib.net.readNet(str(wide / "roundabout.net.xml"))
    lanes = {e.getID(): e.getLaneNumber() for e in net.getEdges()}
    assert {lanes[f"{kind}{a}"] for kind in ("in", "out") for a in range(4)} == {2}
    assert {lanes[f"c{i}"] for i in range(4)} == {2}
    for a in range(4):  # both entry lanes lead into the ring
        entry = net.getEdge(f"in{a}")
        assert {c.getFromLane().getIndex() for targets in entry.getOutgoing().values() for c in targets} == {0, 1}
    record = json.loads((wide / "scenario.json").read_text())
    assert record["params"]["arm_lanes"] == 2 and record["params"]["lanes"] == 2
    assert "--arm-lanes 2" in record["command"] and record["command"].startswith("character-rl scenario roundabout")
    scenario = _scenario(wide)
    assert scenario.spec.arm_lanes == 2 and len(scenario.arms) == 4 and scenario.n_lanes == 2
    scenario.check(_config(wide, n_agents=12))


def test_the_recorded_command_rebuilds_the_same_files(wide: Path, tmp_path: Path) -> None:
    record = json.loads((wide / "scenario.json").read_text())
    argv = shlex.split(record["command"])
    argv[argv.index("--out") + 1] = str(tmp_path / "again")
    assert main(argv[1:]) == 0
    for name in record["files"].values():
        assert _strip_generated((wide / name).read_text()) == _strip_generated(
            (tmp_path / "again" / name).read_text()), name


def test_default_arms_have_one_lane_and_an_old_folder_without_arm_lanes_reads_as_one(
        narrow: Path, tmp_path: Path) -> None:
    assert RoundaboutSpec().arm_lanes == 1
    assert 'id="in0" from="o0" to="r0" numLanes="1"' in (narrow / "roundabout.edg.xml").read_text()
    old = shutil.copytree(narrow, tmp_path / "old")
    record = json.loads((old / "scenario.json").read_text())
    del record["params"]["arm_lanes"]  # as a folder built before the field existed
    (old / "scenario.json").write_text(json.dumps(record))
    assert _scenario(old).spec.arm_lanes == 1
    record["params"]["arm_lanes"] = 2  # a record that disagrees with its net
    (old / "scenario.json").write_text(json.dumps(record))
    with pytest.raises(ValueError) as info:
        load(old)
    assert str(info.value) == (f"arm_lanes: {old}'s scenario.json says 2, but its net has 1 lane(s) on in0; rebuild "
                               "the folder (character-rl scenario roundabout)")


def test_agents_start_on_lane_0_of_two_lane_arms_and_trips_end_at_their_exits(wide: Path) -> None:
    """12 agents at full throttle with random lane requests: SUMO's strategic lane changes take them from lane 0
    to the lanes their trips need, no car collides (agent or flow), and every trip that ends ends on its own exit
    arm."""
    n = 12
    config = _config(wide, n_agents=n)
    core = make_traffic(config)
    assert isinstance(core, NetworkTraffic)
    rng = np.random.default_rng(1)
    try:
        core.reset(0, config.character_space.sample(rng, n), np.full(n, 3.5))
        x = core.policy_inputs(core.observations()[1])
        collided: list[str] = []  # every vehicle SUMO reports in a collision, the flows' cars too
        sumo_step = core.sim.step

        def step() -> list[str]:
            ids = sumo_step()
            collided.extend(ids)
            return ids

        core.sim.step = step  # type: ignore[method-assign]
        start = {core.graph.lane_ids[core._lane_all[core._index[a]]] for a in core.agent_ids}
        assert start <= {f"in{a}_0" for a in range(4)}
        ends, exit_lanes, lanes_driven = 0, set(), set()
        for _ in range(500):
            exits = {a: core.world.arms[int(e)].exit for a, e in zip(core.agent_ids, core._exit, strict=True)}
            driving = core.agent_ids_driving()
            r = core.step(np.column_stack([np.ones(len(x)), rng.uniform(-1, 1, len(x))]))
            assert r.world is not None and not r.crashed.any()
            lanes_driven |= {core.graph.lane_ids[core._lane_all[core._index[a]]] for a in driving if a in core._index}
            for i in np.flatnonzero(r.world["trip_ended"]):
                lane = core.graph.lane_ids[core._lane_all[core._index[driving[i]]]]
                assert lane.rsplit("_", 1)[0] == exits[driving[i]]
                exit_lanes.add(lane)
                ends += 1
            x = core.next_inputs(r)
        assert ends >= 4 and core.trips_ended == ends and core.alive.all() and collided == []
        assert any(lane.startswith("in") and lane.endswith("_1") for lane in lanes_driven)  # left lane of an entry
    finally:
        core.close()


# ---- bad values of the scenario command ----------------------------------------------------------------------

OF_THE_COMMAND = [
    (["--lanes", "0"], "lanes: must be an integer in [1, 6], got 0"),
    (["--lanes", "7"], "lanes: must be an integer in [1, 6], got 7"),
    (["--arms", "9"], "arms: must be an integer in [0, 8], got 9"),
    (["--arms", "-1"], "arms: must be an integer in [0, 8], got -1"),
    (["--arm-lanes", "0"], "arm_lanes: must be an integer in [1, 2] (an arm has at most the ring's 2 lane(s), "
                           "--lanes), got 0"),
    (["--arm-lanes", "3"], "arm_lanes: must be an integer in [1, 2] (an arm has at most the ring's 2 lane(s), "
                           "--lanes), got 3"),
    (["--lanes", "1", "--arm-lanes", "2"], "arm_lanes: must be an integer in [1, 1] (an arm has at most the ring's "
                                           "1 lane(s), --lanes), got 2"),
    (["--radius", "0"], "radius: must be a finite number > 0, got 0"),
    (["--radius", "nan"], "radius: must be a finite number > 0, got nan"),
    (["--radius", "12"], "radius: a 2-lane roundabout needs a radius of at least 12.8 m, got 12"),
    (["--arm-length", "-5"], "arm_length: must be a finite number > 0, got -5"),
    (["--arm-length", "inf"], "arm_length: must be a finite number > 0, got inf"),
    (["--demand", "-1"], "demand: must be a number in [0, 3600] vehicles/hour per arm (3600 per arm lane, 1 here), "
                         "got -1"),
    (["--demand", "inf"], "demand: must be a number in [0, 3600] vehicles/hour per arm (3600 per arm lane, 1 here), "
                          "got inf"),
    (["--arm-lanes", "2", "--demand", "7201"], "demand: must be a number in [0, 7200] vehicles/hour per arm (3600 per "
                                               "arm lane, 2 here), got 7201"),
    (["--seed", "2147483648"], "seed: must be an integer in [0, 2147483647] (SUMO's random seed), got 2147483648"),
    (["--flow-tau", "0"], "flow_tau: must be a finite number > 0, got 0"),
    (["--flow-min-gap", "-1"], "flow_min_gap: must be a number >= 0 m, got -1"),
]


@pytest.mark.parametrize(("options", "message"), OF_THE_COMMAND)
def test_a_bad_value_of_the_command_is_one_error_naming_its_field_and_range_and_writes_nothing(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], options: list[str], message: str) -> None:
    out = tmp_path / "rb"
    assert main(["scenario", "roundabout", *options, "--out", str(out)]) == 2
    assert capsys.readouterr().err == f"error: {message}\n"
    assert list(tmp_path.iterdir()) == []  # no folder, no temporary one beside it


@pytest.mark.parametrize(("options", "message"), [
    (["--arm-lanes", "two"], "argument --arm-lanes: invalid int value: 'two'"),
    (["--lanes", "1.5"], "argument --lanes: invalid int value: '1.5'"),
    (["--seed", "-1"], "argument --seed: must be an integer >= 0, got -1"),
])
def test_a_value_that_is_no_number_of_its_kind_is_the_parsers_one_line_error(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], options: list[str], message: str) -> None:
    with pytest.raises(SystemExit) as info:
        main(["scenario", "roundabout", *options, "--out", str(tmp_path / "rb")])
    assert info.value.code == 2
    assert capsys.readouterr().err == f"error: {message} (see character-rl scenario roundabout --help)\n"
    assert list(tmp_path.iterdir()) == []


def test_a_failed_build_leaves_the_earlier_scenario_in_its_folder_as_it_was(
        narrow: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = shutil.copytree(narrow, tmp_path / "rb")
    before = _files(out)
    for options in (["--arm-lanes", "3"], ["--demand", "-1"], ["--seed", "2147483648"], ["--radius", "1"]):
        assert main(["scenario", "roundabout", *options, "--out", str(out)]) == 2
        assert _files(out) == before and list(tmp_path.iterdir()) == [out]

    def fail(spec: RoundaboutSpec) -> str:
        raise ValueError("routes: refused")

    # a failure after netconvert wrote the net into the temporary folder: that folder goes, the old one stays
    monkeypatch.setattr("character_rl.scenario.roundabout._routes_xml", fail)
    with pytest.raises(ValueError, match=r"^routes: refused$"):
        build_roundabout(RoundaboutSpec(arm_lanes=2), out)
    assert _files(out) == before and list(tmp_path.iterdir()) == [out]


def test_library_only_fields_are_checked_too() -> None:
    RoundaboutSpec(lanes=3, radius_m=19.2)  # exactly the minimum: 2 * 3 * 3.2 m, however the floats round
    RoundaboutSpec(lanes=6, radius_m=38.4, arm_lanes=6)
    for fields, message in ((dict(arc_points=0), "arc_points: must be an integer in [1, inf], got 0"),
                            (dict(speed_limit_mps=0.0), "speed_limit: must be a finite number > 0, got 0"),
                            (dict(duration_s=float("nan")), "duration: must be a finite number > 0, got nan"),
                            (dict(seed=-1), "seed: must be an integer in [0, 2147483647] (SUMO's random seed), got -1"),
                            (dict(arm_lanes=1.5), "arm_lanes: must be an integer in [1, 2] (an arm has at most the "
                                                  "ring's 2 lane(s), --lanes), got 1.5")):
        with pytest.raises(ValueError) as info:
            RoundaboutSpec(**fields)
        assert str(info.value) == message


# ---- bad env inputs on a roundabout --------------------------------------------------------------------------


def _error(scenario: RoundaboutScenario, config: EnvConfig) -> str:
    with pytest.raises(ValueError) as info:
        scenario.check(config)
    return str(info.value)


def test_agents_that_do_not_fit_on_the_entry_arms_are_one_error_before_sumo_starts(wide: Path) -> None:
    scenario = _scenario(wide)
    spacing = min_spacing_m(_config(wide).population().agent_vtype)
    room = scenario.agents_per_arm(spacing) * 4
    assert room > 12
    scenario.check(_config(wide, n_agents=room))
    too_many = _config(wide, n_agents=room + 1)
    message = (f"n_agents: the scenario {wide} has 4 entry arm(s) of 150 m, which hold at most {room} learning agents "
               f"at reset (on each arm's lane 0, {spacing:g} m each, the last 30 m kept free), got {room + 1}; use at "
               f"most {room} agents, longer arms (--arm-length) or more arms (--arms)")
    assert _error(scenario, too_many) == message
    for make in (make_traffic, RoundaboutParallelEnv):
        with pytest.raises(ValueError) as info:
            make(too_many)
        assert str(info.value) == message


def test_laps_speed_and_background_the_roundabout_cannot_take_are_one_error_each(wide: Path) -> None:
    scenario = _scenario(wide)
    scenario.check(_config(wide, laps=MAX_LAPS))
    assert _error(scenario, _config(wide, laps=MAX_LAPS + 1)) == (
        f"laps: must be an integer in 0..{MAX_LAPS} (extra circles per trip), got {MAX_LAPS + 1}")
    for bad in (-1, 1.5):
        with pytest.raises(ValueError) as info:
            _config(wide, laps=bad)
        assert str(info.value) == f"laps: must be an integer >= 0 (extra circles per roundabout trip), got {bad!r}"
    assert _error(scenario, _config(wide, v_max_mps=12.0)) == (
        f"v_max_mps: must be the speed limit of the scenario {wide} (10 m/s), got 12; or build it with "
        "RoundaboutSpec(speed_limit_mps=12)")
    assert _error(scenario, _config(wide, background=(BackgroundGroup(3),))).startswith(
        "background: a roundabout's background traffic is its SUMO flows (--demand)")


def test_a_roundabout_with_fewer_than_two_arms_is_refused_by_the_env(tmp_path: Path) -> None:
    one = _build(tmp_path / "one", "--arms", "1")
    with pytest.raises(ValueError) as info:
        load(one)
    assert str(info.value) == (f"scenario: {one} is a roundabout with 1 arm(s); learning agents' trips need at least 2 "
                               "(character-rl scenario roundabout --arms 2..8)")


def test_the_flows_headway_and_gap_go_into_their_vtype_and_the_recorded_command(tmp_path: Path) -> None:
    assert main(["scenario", "roundabout", "--arms", "3", "--flow-tau", "0.8", "--flow-min-gap", "1.5",
                 "--out", str(tmp_path / "rb")]) == 0
    (vtype,) = ET.parse(tmp_path / "rb" / "roundabout.rou.xml").getroot().iter("vType")
    assert (vtype.get("tau"), vtype.get("minGap")) == ("0.8", "1.5")
    record = json.loads((tmp_path / "rb" / "scenario.json").read_text())
    assert "--flow-tau 0.8 --flow-min-gap 1.5" in record["command"]
    assert (record["params"]["flow_tau_s"], record["params"]["flow_min_gap_m"]) == (0.8, 1.5)
