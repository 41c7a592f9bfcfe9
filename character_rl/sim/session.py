"""One SUMO simulation: start, step, read every vehicle, control learning agents, close.

libsumo (the default) runs SUMO inside this process and is fast, but allows one simulation per process;
TraCI runs SUMO as a separate program and can open sumo-gui so a user can watch. Both expose the same
module-level API, so the session holds whichever one it uses as ``self.api``.
"""

from __future__ import annotations

import operator
import os
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from functools import cached_property
from pathlib import Path
from types import ModuleType, TracebackType

import numpy as np
import traci.constants as tc

from character_rl.scenario.population import AGENT_VTYPE, BACKGROUND_VTYPE, VehicleType
from character_rl.sim.binaries import sumo_binary

# Speed mode bits (SUMO's TraCI docs): 1 safe speed, 2 max accel, 4 max decel, 8 right of way, 16 red lights.
# Agents keep SUMO's safe-speed check as a backstop, but their acceleration bounds are the env's, not the vType's.
SPEED_MODE_AGENT = 1 | 8 | 16
SPEED_MODE_RAW = 0  # no checks at all: the command is applied as is (collisions possible)
SPEED_MODE_DEFAULT = 31
# Lane-change mode: 0 in the low bits = no lane changes of SUMO's own; 512 = a requested change respects the
# other drivers' speed and brake gaps (SUMO's backstop for the safety layer).
LANE_CHANGE_MODE_AGENT = 512
LANE_CHANGE_MODE_RAW = 0  # requested changes happen even into an occupied gap
LANE_CHANGE_MODE_DEFAULT = 1621
_SUBSCRIBED = (tc.VAR_ROAD_ID, tc.VAR_LANEPOSITION, tc.VAR_LANE_INDEX, tc.VAR_SPEED)
_read_subscription = operator.itemgetter(*_SUBSCRIBED)  # one vehicle's results -> (edge, pos, lane, speed)

_libsumo_owner: SumoSession | None = None


class _LaneIds(dict[str, tuple[str, int]]):
    """Lane id -> (edge id, lane index), parsed on first sight: SUMO names lane k of edge e ``e_k``; a
    vehicle on no lane has lane id "" and, like ``getRoadID`` / ``getLaneIndex`` say, edge "" and an
    invalid index."""

    def __init__(self) -> None:
        super().__init__({"": ("", tc.INVALID_INT_VALUE)})

    def __missing__(self, lane_id: str) -> tuple[str, int]:
        edge, _, index = lane_id.rpartition("_")
        self[lane_id] = parsed = (edge, int(index))
        return parsed


class Backend(str, Enum):
    """How SUMO is driven."""

    LIBSUMO = "libsumo"
    TRACI = "traci"


@dataclass
class VehicleStates:
    """A snapshot of every vehicle: ids, edge, lane position (m, front bumper), lane index, speed (m/s)."""

    ids: list[str]
    edge: list[str]
    lane_position_m: np.ndarray
    lane_index: np.ndarray
    speed_mps: np.ndarray

    @cached_property
    def index(self) -> dict[str, int]:
        """Row of each vehicle id."""
        return {vid: i for i, vid in enumerate(self.ids)}

    def __len__(self) -> int:
        return len(self.ids)


def _states(ids: list[str], edge: list[str], lane_position_m: Sequence[float], lane_index: Sequence[int],
            speed_mps: Sequence[float]) -> VehicleStates:
    """A VehicleStates from its columns, with the numeric ones as float64 / int64 arrays."""
    return VehicleStates(ids, edge, np.array(lane_position_m, dtype=np.float64),
                         np.array(lane_index, dtype=np.int64), np.array(speed_mps, dtype=np.float64))


class SumoSession:
    """A SUMO simulation of ``net_file`` with ``route_files``; a context manager.

    ``step_length_s`` is the SUMO step (s). Teleporting is off; collisions are detected and the colliding
    vehicles handled as ``collision_action`` says (SUMO's ``--collision.action``).
    """

    def __init__(
        self,
        net_file: Path | str,
        route_files: Sequence[Path | str] = (),
        *,
        seed: int = 0,
        step_length_s: float = 0.1,
        gui: bool = False,
        backend: Backend | str | None = None,
        collision_action: str = "remove",
        extra_args: Sequence[str] = (),
    ) -> None:
        self.net_file = Path(net_file)
        self.route_files = [Path(p) for p in route_files]
        for path in (self.net_file, *self.route_files):
            if not path.exists():
                raise ValueError(f"scenario file not found: {path}")
        self.seed = int(seed)
        self.step_length_s = float(step_length_s)
        self.gui = gui
        self.backend = Backend(backend) if backend is not None else (Backend.TRACI if gui else Backend.LIBSUMO)
        if gui and self.backend is Backend.LIBSUMO:
            raise ValueError("backend: sumo-gui needs backend='traci' (libsumo has no GUI)")
        if collision_action not in ("remove", "warn", "teleport", "none"):
            raise ValueError(f"collision_action: one of remove, warn, teleport, none; got {collision_action!r}")
        self.collision_action = collision_action
        self.extra_args = list(extra_args)
        self.api: ModuleType | None = None
        self._lengths: dict[str, float] = {}
        self._lane_ids = _LaneIds()
        self._subscribed: set[str] = set()
        self.collisions: list[str] = []

    # ---- life cycle -------------------------------------------------------------------------------------
    def command(self, seed: int | None = None) -> list[str]:
        """The SUMO command line this session runs."""
        binary = sumo_binary("sumo-gui" if self.gui else "sumo")
        args = [
            binary,
            "--net-file", str(self.net_file),
            "--step-length", f"{self.step_length_s:g}",
            "--seed", str(self.seed if seed is None else seed),
            "--time-to-teleport", "-1",
            "--collision.action", self.collision_action,
            "--collision.check-junctions", "true",
            "--no-step-log", "true",
            "--no-warnings", "true",
            "--duration-log.disable", "true",
        ]  # fmt: skip
        if self.route_files:
            args += ["--route-files", ",".join(str(p) for p in self.route_files)]
        if self.gui:
            args += ["--start", "--quit-on-end", "--delay", "50"]
        return args + self.extra_args

    def start(self) -> SumoSession:
        """Start SUMO. A second libsumo session in one process is refused."""
        global _libsumo_owner
        if self.api is not None:
            return self
        if self.backend is Backend.LIBSUMO:
            if _libsumo_owner is not None:
                raise RuntimeError(
                    "libsumo allows one simulation per process and one is already running; close it first, "
                    "use backend='traci', or run the second simulation in another process"
                )
            import libsumo

            libsumo.start(self.command())
            _libsumo_owner = self
            self.api = libsumo
        else:
            if self.gui and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
                raise RuntimeError("sumo-gui needs a display, and none is set (DISPLAY is empty); use gui=False")
            import traci

            label = f"character_rl_{id(self)}"
            traci.start(self.command(), label=label)
            self.api = traci.getConnection(label)
        self._reset_bookkeeping()
        return self

    def reload(self, seed: int | None = None) -> None:
        """Restart the simulation from time 0 with the same files (and a new ``seed``, if given)."""
        api = self._require()
        if seed is not None:
            self.seed = int(seed)
        api.load(self.command()[1:])
        self._reset_bookkeeping()

    def close(self) -> None:
        """Stop SUMO; safe to call twice."""
        global _libsumo_owner
        if self.api is None:
            return
        try:
            self.api.close()
        finally:
            if _libsumo_owner is self:
                _libsumo_owner = None
            self.api = None

    def __enter__(self) -> SumoSession:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def _require(self) -> ModuleType:
        if self.api is None:
            raise RuntimeError("the SUMO session is not running: call start() or use it as a context manager")
        return self.api

    def _reset_bookkeeping(self) -> None:
        self._lengths.clear()
        self._subscribed.clear()
        self.collisions = []

    # ---- time -------------------------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        return float(self._require().simulation.getTime())

    def step(self) -> list[str]:
        """Advance one step; return the ids of vehicles that collided during it."""
        api = self._require()
        api.simulationStep()
        self.collisions = list(api.simulation.getCollidingVehiclesIDList())
        return self.collisions

    def teleport_count(self) -> int:
        """Vehicles that started a teleport in the last step (0 with teleporting off, barring collisions)."""
        return int(self._require().simulation.getStartingTeleportNumber())

    # ---- vehicles ---------------------------------------------------------------------------------------
    def add_vehicle(self, vehicle_id: str, route_id: str, type_id: str, lane: int, lane_position_m: float,
                    speed_mps: float = 0.0, *, subscribe: bool = True) -> None:
        """Insert a vehicle now at an exact lane and position, and (unless told not to) subscribe to its state."""
        api = self._require()
        api.vehicle.add(vehicle_id, route_id, typeID=type_id, depart="now", departLane=str(int(lane)),
                        departPos=f"{lane_position_m:.3f}", departSpeed=f"{speed_mps:.3f}")
        if subscribe:
            self.subscribe(vehicle_id)

    def subscribe(self, vehicle_id: str) -> None:
        """Have every step report this vehicle's edge, lane position, lane index and speed."""
        self._require().vehicle.subscribe(vehicle_id, _SUBSCRIBED)
        self._subscribed.add(vehicle_id)

    def control(self, vehicle_id: str, controlled: bool = True, backstop: bool = True) -> None:
        """Hand a vehicle's speed and lane choice to us, or back to SUMO.

        Controlled with ``backstop``, SUMO keeps its safe-speed and lane-change gap checks; without, every
        command is applied as is.
        """
        api = self._require()
        if not controlled:
            speed_mode, lane_mode = SPEED_MODE_DEFAULT, LANE_CHANGE_MODE_DEFAULT
        elif backstop:
            speed_mode, lane_mode = SPEED_MODE_AGENT, LANE_CHANGE_MODE_AGENT
        else:
            speed_mode, lane_mode = SPEED_MODE_RAW, LANE_CHANGE_MODE_RAW
        api.vehicle.setSpeedMode(vehicle_id, speed_mode)
        api.vehicle.setLaneChangeMode(vehicle_id, lane_mode)

    def read_vehicles(self) -> VehicleStates:
        """The state of every subscribed vehicle still in the simulation, ids sorted (one call, no per-vehicle
        queries: the way to read many vehicles over TraCI)."""
        results = self._require().vehicle.getAllSubscriptionResults()
        if not results:
            return _states([], [], [], [], [])
        edge, pos, lane, speed = zip(*map(_read_subscription, results.values()), strict=True)
        return _states(list(results), list(edge), pos, lane, speed)

    def poll_vehicles(self) -> VehicleStates:
        """The state of every vehicle in the simulation, ids sorted, by direct queries (3 per vehicle: lane
        id, lane position, speed; the edge and lane index are parsed from the lane id).

        On libsumo this is cheaper than subscriptions, whose results SUMO assembles in every step whether
        read or not (~14 us a step less for 21 vehicles, read included); over TraCI each query is a round
        trip, so use subscriptions and :meth:`read_vehicles` there.
        """
        vehicle = self._require().vehicle
        ids = sorted(vehicle.getIDList())
        if not ids:
            return _states([], [], [], [], [])
        edge, lane = zip(*map(self._lane_ids.__getitem__, map(vehicle.getLaneID, ids)), strict=True)
        return _states(ids, list(edge), list(map(vehicle.getLanePosition, ids)), lane,
                       list(map(vehicle.getSpeed, ids)))

    def vehicle_lengths(self, ids: Sequence[str]) -> np.ndarray:
        """Vehicle lengths (m), cached per vehicle."""
        api = self._require()
        for vid in ids:
            if vid not in self._lengths:
                self._lengths[vid] = float(api.vehicle.getLength(vid))
        return np.array([self._lengths[v] for v in ids])

    def set_speeds(self, ids: Sequence[str], speed_mps: np.ndarray) -> None:
        """Command each vehicle's speed for the next step (m/s); SUMO's safe-speed check still applies."""
        set_speed = self._require().vehicle.setSpeed
        for vid, v in zip(ids, np.asarray(speed_mps, dtype=np.float64).tolist(), strict=True):
            set_speed(vid, v)

    def request_lane_changes(self, ids: Sequence[str], lane_index: np.ndarray) -> None:
        """Ask each vehicle to move to ``lane_index`` during the next step (SUMO refuses unsafe ones)."""
        change = self._require().vehicle.changeLane
        for vid, lane in zip(ids, np.asarray(lane_index).tolist(), strict=True):
            change(vid, int(lane), self.step_length_s)

    def remove_vehicle(self, vehicle_id: str) -> None:
        """Take a vehicle off the road."""
        api = self._require()
        if vehicle_id in api.vehicle.getIDList():
            api.vehicle.remove(vehicle_id)
        self._subscribed.discard(vehicle_id)

    def define_vtype(self, vtype: VehicleType) -> None:
        """Make ``vtype`` known to the running simulation (copied from a route-file type of its car-following model)."""
        api = self._require()
        if vtype.id in api.vehicletype.getIDList():
            return
        base = {"IDM": BACKGROUND_VTYPE.id, "Krauss": AGENT_VTYPE.id}.get(vtype.car_follow_model)
        if base is None:
            raise ValueError(f"vtype {vtype.id}: car_follow_model must be IDM or Krauss, "
                             f"got {vtype.car_follow_model!r}")
        vt = api.vehicletype
        vt.copy(base, vtype.id)
        vt.setLength(vtype.id, vtype.length_m)
        vt.setMinGap(vtype.id, vtype.min_gap_m)
        vt.setAccel(vtype.id, vtype.accel_mps2)
        vt.setDecel(vtype.id, vtype.decel_mps2)
        vt.setEmergencyDecel(vtype.id, vtype.emergency_decel_mps2)
        vt.setTau(vtype.id, vtype.tau_s)
        vt.setImperfection(vtype.id, vtype.sigma)
        vt.setMaxSpeed(vtype.id, vtype.max_speed_mps)
        vt.setSpeedFactor(vtype.id, vtype.speed_factor)
        vt.setSpeedDeviation(vtype.id, vtype.speed_dev)
        r, g, b = (int(255 * float(x)) for x in vtype.color.split(","))
        vt.setColor(vtype.id, (r, g, b, 255))
