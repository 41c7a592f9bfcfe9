"""The lane graph of a SUMO network: every lane, its side-by-side neighbours and its connections, as arrays.

:func:`read_lane_graph` parses a ``.net.xml`` into a :class:`LaneGraph` (input of :mod:`character_rl.env.neighbours`);
lanes are numbered 0..L-1 in file order, normal and internal (junction) lanes alike; lengths in metres.

Left, same and right: on one edge (normal or internal) lane ``i`` has lane ``i + 1`` on its left and
``i - 1`` on its right (SUMO counts lane 0 from the right), as on the ring; the outermost lanes have none
(-1, a wall to the observation). Across a junction lanes are linked only by connections: a connection with
an internal lane (``via``) links the incoming lane to that internal lane and the internal lane on to the
outgoing lane (or the next internal lane); without internal links (``--no-internal-links``, the ring) it
links the two normal lanes directly. Pedestrian crossings and walking areas are left out. ``yields`` marks the
internal lanes of the links that must yield (a connection whose state is lower case, e.g. 'm': a roundabout's
entries); ``junction`` numbers the junction an internal lane belongs to (SUMO names an internal edge
``:<junction>_<n>``), -1 for a normal lane.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

_SKIPPED_FUNCTIONS = ("crossing", "walkingarea")


def _csr(pairs: list[tuple[int, int]], n: int) -> tuple[np.ndarray, np.ndarray]:
    """Row pointers [n + 1] and column indices of the distinct (row, column) pairs, rows in order."""
    unique = sorted(set(pairs))
    rows = np.array([r for r, _ in unique], dtype=np.int64)
    cols = np.array([c for _, c in unique], dtype=np.int64)
    ptr = np.zeros(n + 1, dtype=np.int64)
    np.add.at(ptr, rows + 1, 1)
    return np.cumsum(ptr), cols


@dataclass(frozen=True, eq=False)
class LaneGraph:
    """Every lane of a network (index 0..L-1): id, length (m), speed limit (m/s), edge, index within the edge
    (0 = rightmost), whether it is a junction's internal lane and of which junction (``junction``, -1: none),
    whether it is on a yielding link (``yields``, see the module), its left and right lanes (-1: none) and its
    successors and predecessors by connection (CSR: ``succ[succ_ptr[l]:succ_ptr[l + 1]]``). Compared and hashed by
    identity, so that searches can cache what they derive from one graph."""

    lane_ids: tuple[str, ...]
    edge_ids: tuple[str, ...]
    lane_edge: np.ndarray
    lane_index: np.ndarray
    length_m: np.ndarray
    speed_mps: np.ndarray
    internal: np.ndarray
    left: np.ndarray
    right: np.ndarray
    succ_ptr: np.ndarray
    succ: np.ndarray
    pred_ptr: np.ndarray
    pred: np.ndarray
    yields: np.ndarray
    junction: np.ndarray
    _lane_of: dict[str, int] = field(init=False, repr=False)
    _edge_of: dict[str, int] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_lane_of", {lane: i for i, lane in enumerate(self.lane_ids)})
        object.__setattr__(self, "_edge_of", {edge: i for i, edge in enumerate(self.edge_ids)})
        for name in ("lane_edge", "lane_index", "length_m", "speed_mps", "internal", "left", "right", "succ_ptr",
                     "succ", "pred_ptr", "pred", "yields", "junction"):
            getattr(self, name).flags.writeable = False

    @property
    def n_lanes(self) -> int:
        return len(self.lane_ids)

    def lane(self, lane_id: str) -> int:
        """The index of a lane id; ValueError when the network has no such lane."""
        try:
            return self._lane_of[lane_id]
        except KeyError:
            raise ValueError(f"lane: the network has no lane {lane_id!r}") from None

    def lanes(self, lane_ids: list[str] | tuple[str, ...]) -> np.ndarray:
        """Indices [n] of lane ids."""
        return np.array([self.lane(lane_id) for lane_id in lane_ids], dtype=np.int64)

    def edge(self, edge_id: str) -> int:
        """The index of an edge id; ValueError when the network has no such edge."""
        try:
            return self._edge_of[edge_id]
        except KeyError:
            raise ValueError(f"edge: the network has no edge {edge_id!r}") from None

    def edges(self, edge_ids: list[str] | tuple[str, ...]) -> np.ndarray:
        """Indices [n] of edge ids."""
        return np.array([self.edge(edge_id) for edge_id in edge_ids], dtype=np.int64)

    def successors(self, lane: int) -> np.ndarray:
        return self.succ[self.succ_ptr[lane] : self.succ_ptr[lane + 1]]

    def predecessors(self, lane: int) -> np.ndarray:
        return self.pred[self.pred_ptr[lane] : self.pred_ptr[lane + 1]]

    def lane_change_between(self, before: int, after: int) -> int:
        """The lane change (-1 right, 0, +1 left) that took a car from lane ``before`` to lane ``after`` in one
        step, following the lanes' continuation up to three lanes on (through a junction's internal lanes, across
        edges); 0 when ``after`` lies on that way or neither side lane of it leads there."""
        way, frontier = [before], [before]
        for _ in range(3):
            frontier = [int(s) for lane in frontier for s in self.successors(lane)]
            way += frontier
        if after in way:
            return 0
        if any(self.left[lane] == after for lane in way):
            return 1
        return -1 if any(self.right[lane] == after for lane in way) else 0


def read_lane_graph(net_file: Path | str) -> LaneGraph:
    """The :class:`LaneGraph` of a ``.net.xml``; one ValueError when the file is missing or not a SUMO net."""
    path = Path(net_file)
    if not path.is_file():
        raise ValueError(f"net: file not found: {path}")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise ValueError(f"net: {path} is not a SUMO network (not XML: {exc})") from None
    if root.tag != "net":
        raise ValueError(f"net: {path} is not a SUMO network (its root element is <{root.tag}>, not <net>)")

    lane_ids: list[str] = []
    edge_ids: list[str] = []
    lane_edge: list[int] = []
    lane_index: list[int] = []
    length: list[float] = []
    speed: list[float] = []
    internal: list[bool] = []
    by_edge: dict[str, dict[int, int]] = {}
    try:
        for edge in root.iter("edge"):
            function = edge.get("function", "normal")
            if function in _SKIPPED_FUNCTIONS:
                continue
            edge_id = edge.attrib["id"]
            edge_ids.append(edge_id)
            lanes = by_edge.setdefault(edge_id, {})
            for lane in edge.iter("lane"):
                lanes[int(lane.attrib["index"])] = len(lane_ids)
                lane_ids.append(lane.attrib["id"])
                lane_edge.append(len(edge_ids) - 1)
                lane_index.append(int(lane.attrib["index"]))
                length.append(float(lane.attrib["length"]))
                speed.append(float(lane.attrib["speed"]))
                internal.append(function == "internal")
        lane_of = {lane: i for i, lane in enumerate(lane_ids)}
        links: list[tuple[int, int]] = []
        yielding: set[int] = set()
        for conn in root.iter("connection"):
            source = by_edge.get(conn.attrib["from"], {}).get(int(conn.attrib["fromLane"]))
            if source is None:
                continue  # a connection of a skipped (pedestrian) edge
            via = conn.get("via")
            target = lane_of.get(via) if via else by_edge.get(conn.attrib["to"], {}).get(int(conn.attrib["toLane"]))
            if target is not None:
                links.append((source, target))
                if via and conn.get("state", "M").islower():
                    yielding.add(target)
    except (KeyError, ValueError) as exc:
        raise ValueError(f"net: {path} is not a SUMO network (bad edge, lane or connection: {exc})") from None
    if not lane_ids:
        raise ValueError(f"net: {path} has no lanes")

    n = len(lane_ids)
    junctions: dict[str, int] = {}
    junction = np.array([junctions.setdefault(edge_ids[e][1:].rsplit("_", 1)[0], len(junctions)) if inside else -1
                         for e, inside in zip(lane_edge, internal, strict=True)], dtype=np.int64)
    left = np.full(n, -1, dtype=np.int64)
    right = np.full(n, -1, dtype=np.int64)
    for side_by_side in by_edge.values():
        for index, row in side_by_side.items():
            left[row] = side_by_side.get(index + 1, -1)
            right[row] = side_by_side.get(index - 1, -1)
    succ_ptr, succ = _csr(links, n)
    pred_ptr, pred = _csr([(b, a) for a, b in links], n)
    return LaneGraph(lane_ids=tuple(lane_ids), edge_ids=tuple(edge_ids),
                     lane_edge=np.array(lane_edge, dtype=np.int64), lane_index=np.array(lane_index, dtype=np.int64),
                     length_m=np.array(length, dtype=np.float64), speed_mps=np.array(speed, dtype=np.float64),
                     internal=np.array(internal, dtype=bool),
                     left=left, right=right, succ_ptr=succ_ptr, succ=succ, pred_ptr=pred_ptr, pred=pred,
                     yields=np.isin(np.arange(n), sorted(yielding)), junction=junction)
