"""The SUMO session on real SUMO: circulation, safety, determinism, one libsumo per process."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from character_rl.scenario.population import BACKGROUND_VTYPE, BackgroundGroup, Population, place_on_ring
from character_rl.scenario.ring import RingGeometry, route_id
from character_rl.scenario.roundabout import RoundaboutSpec, build_roundabout
from tests.helpers import scenario_session


def test_default_ring_runs_3000_steps_without_teleport_or_collision(default_scenario: Path) -> None:
    with scenario_session(default_scenario) as sim:
        sim.step()
        for vid in sim.api.vehicle.getIDList():
            sim.subscribe(vid)
        collisions = teleports = 0
        for _ in range(3000):
            collisions += len(sim.step())
            teleports += sim.teleport_count()
        state = sim.read_vehicles()
    assert len(state) == 21
    assert collisions == 0 and teleports == 0
    assert state.speed_mps.mean() > 1.0, "vehicles keep circulating"


def _trajectory(scenario: Path, seed: int, steps: int = 300) -> np.ndarray:
    geometry = RingGeometry.from_net(scenario / "ring.net.xml")
    pop = Population(agents=(), background=(BackgroundGroup(count=21, vtype=BACKGROUND_VTYPE),))
    placement = place_on_ring(pop, geometry.length_m, geometry.n_lanes, np.random.default_rng(seed))
    rows = []
    with scenario_session(scenario, seed=seed, with_vehicles=False) as sim:
        for vid, lane, pos in zip(placement.vehicle_ids, placement.lane, placement.position_m, strict=True):
            edge, lane_pos = geometry.locate(float(pos))
            sim.add_vehicle(vid, route_id(edge), BACKGROUND_VTYPE.id, int(lane), lane_pos)
        for _ in range(steps):
            sim.step()
            s = sim.vehicles()
            order = np.argsort(s.ids)
            rows.append(np.concatenate([s.lane_position_m[order], s.speed_mps[order], s.lane_index[order]]))
    return np.array(rows)


def test_same_seed_same_trajectories_other_seed_other(default_scenario: Path) -> None:
    a, b, c = (_trajectory(default_scenario, s) for s in (7, 7, 8))
    assert np.array_equal(a, b)
    assert a.shape != c.shape or not np.array_equal(a, c)


def test_second_libsumo_session_is_refused(default_scenario: Path) -> None:
    with scenario_session(default_scenario), pytest.raises(RuntimeError, match="one simulation per process"):
        scenario_session(default_scenario).start()


def test_traci_backend_runs_beside_libsumo(default_scenario: Path) -> None:
    with scenario_session(default_scenario) as fast, scenario_session(default_scenario, backend="traci") as slow:
        for _ in range(20):
            fast.step()
            slow.step()
        assert fast.time_s == pytest.approx(slow.time_s) == pytest.approx(2.0)


def test_both_backends_drive_the_same_episode_bit_for_bit() -> None:
    from character_rl.env.config import EnvConfig
    from character_rl.env.core import RingTraffic

    observed = []
    for backend in ("libsumo", "traci"):
        core = RingTraffic(EnvConfig(n_agents=6, background=(BackgroundGroup(4),), backend=backend))
        rng = np.random.default_rng(0)
        try:
            core.reset(5, rng.uniform(0, 2, (6, 3)), np.full(6, 3.5))
            steps = [core.step(rng.uniform(-1, 1, (6, 2))).obs_phys.copy() for _ in range(100)]
        finally:
            core.close()
        observed.append(np.stack(steps))
    np.testing.assert_array_equal(observed[0], observed[1])


def test_roundabout_flows_get_through(tmp_path: Path) -> None:
    out = build_roundabout(RoundaboutSpec(arms=4, demand_vph=600), tmp_path / "rb")
    arrived = 0
    with scenario_session(out, with_vehicles=False, seed=1) as sim:  # its traffic: the routes' flows
        for _ in range(3000):
            sim.step()
            arrived += sim.api.simulation.getArrivedNumber()
    # 4 arms x 600 veh/h over 300 s = 200 expected entries; most must have left again.
    assert arrived > 100


def test_read_vehicles_gives_typed_columns_and_a_row_index(default_scenario: Path) -> None:
    with scenario_session(default_scenario) as sim:
        sim.step()
        empty = sim.read_vehicles()  # nobody subscribed yet
        for vid in sim.api.vehicle.getIDList():
            sim.subscribe(vid)
        sim.step()
        state = sim.read_vehicles()
        speed_of_first = sim.api.vehicle.getSpeed(state.ids[0])
    assert len(empty) == 0 and empty.lane_index.dtype == np.int64 and empty.index == {}
    assert len(state) == 21 and len(state.edge) == 21
    assert state.lane_position_m.dtype == state.speed_mps.dtype == np.float64 and state.lane_index.dtype == np.int64
    assert state.index == {vid: i for i, vid in enumerate(state.ids)}
    assert state.speed_mps[0] == speed_of_first
