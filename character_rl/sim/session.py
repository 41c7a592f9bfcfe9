"""One SUMO simulation: start, step, read every vehicle, control learning agents, close.

libsumo (the default) runs SUMO inside this process and is fast, but allows one simulation per process;
TraCI runs SUMO as a separate program and can open sumo-gui so a user can watch. Both expose the same
module-level API, so the session holds whichever one it uses as ``self.api``, and reads the vehicles the way
that backend does cheaper (:meth:`SumoSession.vehicles`). It knows nothing of scenarios: files, vTypes and
route ids are its callers'.
"""

from __future__ import annotations

import contextlib
import operator
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from enum import Enum
from functools import cached_property
from pathlib import Path
from types import ModuleType, TracebackType

import numpy as np
import traci.constants as tc

from character_rl.sim.binaries import sumo_binary
from character_rl.sim.vtype import VehicleType

# Speed mode bits (SUMO's TraCI docs): 1 safe speed, 2 max accel, 4 max decel, 8 right of way, 16 red lights.
# Agents keep SUMO's safe-speed check as a backstop, but their acceleration bounds are the env's, not the vType's.
SPEED_MODE_AGENT = 1 | 8 | 16
SPEED_MODE_RAW = 0  # no checks at all: the command is applied as is (collisions possible)
# Lane-change mode: 0 in the low bits = no lane changes of SUMO's own; 512 = a requested change respects the
# other drivers' speed and brake gaps (SUMO's backstop for the safety layer).
LANE_CHANGE_MODE_AGENT = 512
LANE_CHANGE_MODE_RAW = 0  # requested changes happen even into an occupied gap
LANE_CHANGE_STRATEGIC = 1  # bit of SUMO's strategic changes (to follow the route) unless they conflict with ours
# A subscription reports these per vehicle: lane id (-> edge and lane index), lane position, speed.
_SUBSCRIBED = (tc.VAR_LANE_ID, tc.VAR_LANEPOSITION, tc.VAR_SPEED)
_read_subscription = operator.itemgetter(*_SUBSCRIBED)  # one vehicle's results -> (lane id, pos, speed)

_libsumo_owner: SumoSession | None = None


def libsumo_in_use() -> bool:
    """Whether a libsumo simulation runs in this process now (a second one would be refused)."""
    return _libsumo_owner is not None


class LaneTable(dict[str, int]):
    """Lane id -> a small integer code, numbered in order of first sight and never renumbered; ``edge[code]``
    and ``index[code]`` are that lane's edge id and lane index (SUMO names lane k of edge e ``e_k``). Code 0
    is a vehicle on no lane (lane id ""): edge "" and, as ``getLaneIndex`` says then, an invalid index."""

    def __init__(self) -> None:
        super().__init__({"": 0})
        self.edge: list[str] = [""]
        self.index: list[int] = [tc.INVALID_INT_VALUE]

    def __missing__(self, lane_id: str) -> int:
        edge, _, index = lane_id.rpartition("_")
        self[lane_id] = code = len(self.edge)
        self.edge.append(edge)
        self.index.append(int(index))
        return code


@dataclass(frozen=True)
class _VehicleCalls:
    """The per-step SUMO calls: the per-vehicle ones of a read and of a command, the step itself, the collisions
    of the step and whether it may have changed the set of vehicles. On libsumo these are its compiled functions
    themselves (``libsumo._libsumo``), skipping the Python wrapper libsumo puts around each; over TraCI, the
    connection's methods (each a round trip, so no cheap checks: the set of vehicles is read anew every time)."""

    id_list: Callable[[], tuple[str, ...]]
    lane_id: Callable[[str], str]
    lane_position: Callable[[str], float]
    speed: Callable[[str], float]
    set_speed: Callable[[str, float], None]
    change_lane: Callable[[str, int, float], None]
    collided: Callable[[], list[str]]
    roster_moved: Callable[[], bool]  # did vehicles depart, arrive or teleport in the last step?
    simulation_step: Callable[[], object]

    @classmethod
    def of(cls, api: ModuleType, backend: Backend) -> _VehicleCalls:
        if backend is Backend.LIBSUMO:
            import libsumo._libsumo as compiled

            colliding, colliding_ids = (compiled.simulation_getCollidingVehiclesNumber,
                                        compiled.simulation_getCollidingVehiclesIDList)
            departed, arrived, teleported = (compiled.simulation_getDepartedNumber,
                                             compiled.simulation_getArrivedNumber,
                                             compiled.simulation_getStartingTeleportNumber)

            def collided() -> list[str]:
                return list(colliding_ids()) if colliding() else []

            def roster_moved() -> bool:
                return bool(departed() or arrived() or teleported())

            return cls(compiled.vehicle_getIDList, compiled.vehicle_getLaneID, compiled.vehicle_getLanePosition,
                       compiled.vehicle_getSpeed, compiled.vehicle_setSpeed, compiled.vehicle_changeLane, collided,
                       roster_moved, compiled.simulation_step)
        v, sim = api.vehicle, api.simulation
        return cls(v.getIDList, v.getLaneID, v.getLanePosition, v.getSpeed, v.setSpeed, v.changeLane,
                   lambda: list(sim.getCollidingVehiclesIDList()), lambda: True, api.simulationStep)


class Backend(str, Enum):
    """How SUMO is driven."""

    LIBSUMO = "libsumo"
    TRACI = "traci"


@dataclass
class VehicleStates:
    """A snapshot of every vehicle: ids, lane (a code of ``lanes``), lane position (m, front bumper), speed
    (m/s); the edge and lane index of each vehicle follow from its lane code."""

    ids: list[str]
    lane_code: np.ndarray
    lane_position_m: np.ndarray
    speed_mps: np.ndarray
    lanes: LaneTable

    @cached_property
    def index(self) -> dict[str, int]:
        """Row of each vehicle id."""
        return {vid: i for i, vid in enumerate(self.ids)}

    @cached_property
    def edge(self) -> list[str]:
        """Edge id of each vehicle."""
        return [self.lanes.edge[code] for code in self.lane_code.tolist()]

    @cached_property
    def lane_index(self) -> np.ndarray:
        """Lane index of each vehicle (int64)."""
        return np.array(self.lanes.index, dtype=np.int64)[self.lane_code]

    def __len__(self) -> int:
        return len(self.ids)


class SumoSession:
    """A SUMO simulation of ``net_file`` with ``route_files``; a context manager.

    ``step_length_s`` is the SUMO step (s). Teleporting is off; collisions are detected and the colliding
    vehicles removed (SUMO's ``--collision.action remove``).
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
        self.extra_args = list(extra_args)
        self.api: ModuleType | None = None
        self._lengths: dict[str, float] = {}
        self._routes: set[str] = set()  # routes added at run time (gone after a reload)
        self.lanes = LaneTable()
        self._calls: _VehicleCalls | None = None
        self._roster: list[str] | None = None  # the sorted vehicle ids, while no step can have changed them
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
            "--collision.action", "remove",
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

            try:
                libsumo.start(self.command())
            except libsumo.TraCIException as exc:
                with contextlib.suppress(Exception):
                    libsumo.close()
                raise ValueError(f"scenario: SUMO could not load {self.net_file} and its routes: {exc}") from None
            _libsumo_owner = self
            self.api = libsumo
        else:
            if self.gui and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
                raise RuntimeError("sumo-gui needs a display, and none is set (DISPLAY is empty); use gui=False")
            import traci

            label = f"character_rl_{id(self)}"
            try:
                traci.start(self.command(), label=label)
            except (traci.exceptions.TraCIException, traci.exceptions.FatalTraCIError) as exc:
                raise ValueError(f"scenario: SUMO could not load {self.net_file} and its routes: {exc}") from None
            self.api = traci.getConnection(label)
        self._calls = _VehicleCalls.of(self.api, self.backend)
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
            self.api = self._calls = None

    def __enter__(self) -> SumoSession:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def _require(self) -> ModuleType:
        if self.api is None:
            raise RuntimeError("the SUMO session is not running: call start() or use it as a context manager")
        return self.api

    def _vehicle_calls(self) -> _VehicleCalls:
        self._require()
        assert self._calls is not None  # set whenever api is
        return self._calls

    def _reset_bookkeeping(self) -> None:
        self._roster = None
        self._lengths.clear()
        self._routes.clear()
        self.collisions = []

    # ---- time -------------------------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        return float(self._require().simulation.getTime())

    def step(self) -> list[str]:
        """Advance one step; return the ids of vehicles that collided during it."""
        calls = self._vehicle_calls()
        calls.simulation_step()
        self.collisions = calls.collided()
        if self.collisions or calls.roster_moved():
            self._roster = None
        return self.collisions

    def teleport_count(self) -> int:
        """Vehicles that started a teleport in the last step (0 with teleporting off, barring collisions)."""
        return int(self._require().simulation.getStartingTeleportNumber())

    # ---- vehicles ---------------------------------------------------------------------------------------
    def add_vehicle(self, vehicle_id: str, route_id: str, type_id: str, lane: int, lane_position_m: float,
                    speed_mps: float = 0.0) -> None:
        """Insert a vehicle now at an exact lane and position; over TraCI, subscribe to its state (:meth:`vehicles`)."""
        api = self._require()
        api.vehicle.add(vehicle_id, route_id, typeID=type_id, depart="now", departLane=str(int(lane)),
                        departPos=f"{lane_position_m:.3f}", departSpeed=f"{speed_mps:.3f}")
        self._roster = None
        if self.backend is Backend.TRACI:
            self.subscribe(vehicle_id)

    def subscribe(self, vehicle_id: str) -> None:
        """Have every step report this vehicle's edge, lane position, lane index and speed."""
        self._require().vehicle.subscribe(vehicle_id, _SUBSCRIBED)

    def control(self, vehicle_id: str, backstop: bool = True, strategic: bool = False) -> None:
        """Hand a vehicle's speed and lane choice to us.

        With ``backstop``, SUMO keeps its safe-speed and lane-change gap checks; without, every command is
        applied as is. With ``strategic``, SUMO still changes lanes where the vehicle's route needs a lane
        (lane-change mode bit 1: unless that conflicts with a request of ours).
        """
        api = self._require()
        if backstop:
            speed_mode, lane_mode = SPEED_MODE_AGENT, LANE_CHANGE_MODE_AGENT
        else:
            speed_mode, lane_mode = SPEED_MODE_RAW, LANE_CHANGE_MODE_RAW
        api.vehicle.setSpeedMode(vehicle_id, speed_mode)
        api.vehicle.setLaneChangeMode(vehicle_id, lane_mode | (LANE_CHANGE_STRATEGIC if strategic else 0))

    def add_route(self, route_id: str, edges: Sequence[str]) -> None:
        """Make the route ``route_id`` (edge ids in driving order) known to the running simulation, once."""
        api = self._require()
        if route_id not in self._routes:
            api.route.add(route_id, list(edges))
            self._routes.add(route_id)

    def route_of(self, vehicle_id: str) -> tuple[str, ...]:
        """The edges of a vehicle's route."""
        return tuple(self._require().vehicle.getRoute(vehicle_id))

    def vehicles(self) -> VehicleStates:
        """The state of every vehicle, ids sorted, read the backend's cheaper way: on libsumo by direct queries
        (:meth:`poll_vehicles`), over TraCI by the subscriptions :meth:`add_vehicle` made (:meth:`read_vehicles`)."""
        return self.poll_vehicles() if self.backend is Backend.LIBSUMO else self.read_vehicles()

    def read_vehicles(self) -> VehicleStates:
        """The state of every subscribed vehicle still in the simulation, ids sorted (one call, no per-vehicle
        queries: the way to read many vehicles over TraCI)."""
        results = self._require().vehicle.getAllSubscriptionResults()
        ids = sorted(results)
        lane, pos, speed = zip(*map(_read_subscription, map(results.__getitem__, ids)), strict=True) if ids \
            else ((), (), ())
        return self._states(ids, lane, pos, speed)

    def poll_vehicles(self) -> VehicleStates:
        """The state of every vehicle in the simulation, ids sorted, by direct queries (3 per vehicle: lane
        id, lane position, speed). The ids are SUMO's list read again only after a step in which vehicles
        departed, arrived, teleported or collided (or one was added or removed here); until then every
        poll shares that one list, which is not to be modified. On libsumo this is cheaper than subscriptions,
        whose results SUMO assembles in every step whether read or not; over TraCI each query is a round trip.
        """
        calls = self._vehicle_calls()
        if self._roster is None:
            self._roster = sorted(calls.id_list())
        ids = self._roster
        return self._states(ids, map(calls.lane_id, ids), map(calls.lane_position, ids), map(calls.speed, ids))

    def _states(self, ids: list[str], lane_id: Iterable[str], lane_position_m: Iterable[float],
                speed_mps: Iterable[float]) -> VehicleStates:
        """A VehicleStates from its columns (lane codes int64, the others float64)."""
        n = len(ids)
        return VehicleStates(ids, np.fromiter(map(self.lanes.__getitem__, lane_id), np.int64, n),
                             np.fromiter(lane_position_m, np.float64, n), np.fromiter(speed_mps, np.float64, n),
                             self.lanes)

    def vehicle_lengths(self, ids: Sequence[str]) -> np.ndarray:
        """Vehicle lengths (m), cached per vehicle."""
        api = self._require()
        for vid in ids:
            if vid not in self._lengths:
                self._lengths[vid] = float(api.vehicle.getLength(vid))
        return np.array([self._lengths[v] for v in ids])

    def drive(self, ids: Sequence[str], speed_mps: np.ndarray, lane_index: np.ndarray) -> None:
        """Command each vehicle's speed (m/s) for the next step and ask it to move to lane ``lane_index``
        during that step (-1: no lane change). SUMO's backstops (speed and lane-change modes) still apply."""
        calls = self._vehicle_calls()
        set_speed, change_lane, duration_s = calls.set_speed, calls.change_lane, self.step_length_s
        for vid, v, lane in zip(ids, np.asarray(speed_mps, dtype=np.float64).tolist(),
                                np.asarray(lane_index, dtype=np.int64).tolist(), strict=True):
            set_speed(vid, v)
            if lane >= 0:
                change_lane(vid, lane, duration_s)

    def remove_vehicle(self, vehicle_id: str) -> None:
        """Take a vehicle off the road."""
        api = self._require()
        if vehicle_id in api.vehicle.getIDList():
            api.vehicle.remove(vehicle_id)
        self._roster = None

    def tune_vtype(self, vtype: VehicleType) -> None:
        """Give the loaded vType ``vtype.id`` the speed cap (m/s), stopped gap (m), braking (m/s^2) and Krauss
        tau (s) of ``vtype``."""
        vt = self._require().vehicletype
        vt.setMaxSpeed(vtype.id, vtype.max_speed_mps)
        vt.setMinGap(vtype.id, vtype.min_gap_m)
        vt.setDecel(vtype.id, vtype.decel_mps2)
        vt.setEmergencyDecel(vtype.id, vtype.emergency_decel_mps2)
        vt.setTau(vtype.id, vtype.tau_s)

    def define_vtype(self, vtype: VehicleType, base: str) -> None:
        """Make ``vtype`` known to the running simulation, as a copy of the loaded type ``base`` (a route-file type
        of its car-following model, whose other fields, such as the lane-change model, it keeps)."""
        api = self._require()
        if vtype.id in api.vehicletype.getIDList():
            return
        vt = api.vehicletype
        vt.copy(base, vtype.id)
        vt.setLength(vtype.id, vtype.length_m)
        vt.setAccel(vtype.id, vtype.accel_mps2)
        self.tune_vtype(vtype)
        vt.setImperfection(vtype.id, vtype.sigma)
        vt.setSpeedFactor(vtype.id, vtype.speed_factor)
        vt.setSpeedDeviation(vtype.id, vtype.speed_dev)
        r, g, b = (int(255 * float(x)) for x in vtype.color.split(","))
        vt.setColor(vtype.id, (r, g, b, 255))
