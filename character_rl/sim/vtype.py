"""A SUMO vehicle type (vType): the fields the env, the scenarios and the session give SUMO."""

from __future__ import annotations

import math
from dataclasses import dataclass
from xml.sax.saxutils import quoteattr

CAR_FOLLOW_MODELS = ("Krauss", "KraussOrig1", "KraussPS", "KraussAB", "SmartSK", "Daniel1", "PWagner2009",
                     "BKerner", "IDM", "IDMM", "EIDM", "Wiedemann", "W99", "ACC", "CACC", "CC", "Rail")
"""SUMO's car-following models (the vType attribute carFollowModel)."""
LANE_CHANGE_MODELS = ("LC2013", "LC2013_CC", "SL2015", "DK2008")
"""SUMO's lane-change models (the vType attribute laneChangeModel)."""


@dataclass(frozen=True)
class VehicleType:
    """A SUMO vType. Lengths in m, speeds in m/s, accelerations in m/s^2, tau in s."""

    id: str
    length_m: float = 5.0
    min_gap_m: float = 2.5
    accel_mps2: float = 1.0
    decel_mps2: float = 4.5
    emergency_decel_mps2: float = 9.0
    tau_s: float = 1.0
    sigma: float = 0.0
    max_speed_mps: float = 10.0
    speed_factor: float = 1.0
    speed_dev: float = 0.0
    car_follow_model: str = "IDM"
    lane_change_model: str = "LC2013"
    color: str = "1,1,0"

    def __post_init__(self) -> None:
        for name in ("length_m", "accel_mps2", "decel_mps2", "emergency_decel_mps2", "tau_s", "max_speed_mps"):
            if not getattr(self, name) > 0:
                raise ValueError(f"vtype {self.id}: {name} must be > 0, got {getattr(self, name)}")
        if self.min_gap_m < 0:
            raise ValueError(f"vtype {self.id}: min_gap_m must be >= 0, got {self.min_gap_m}")
        if not 0 <= self.sigma <= 1:
            raise ValueError(f"vtype {self.id}: sigma must be in [0, 1], got {self.sigma}")
        if not 0 < self.speed_factor < math.inf:
            raise ValueError(f"vtype {self.id}: speed_factor must be a finite number > 0, got {self.speed_factor}")
        if not 0 <= self.speed_dev < math.inf:
            raise ValueError(f"vtype {self.id}: speed_dev must be a finite number >= 0, got {self.speed_dev}")
        for name, known in (("car_follow_model", CAR_FOLLOW_MODELS), ("lane_change_model", LANE_CHANGE_MODELS)):
            if getattr(self, name) not in known:
                raise ValueError(f"vtype {self.id}: {name} must be one of SUMO's {', '.join(known)}; "
                                 f"got {getattr(self, name)!r}")
        try:
            rgb = [float(x) for x in self.color.split(",")]
        except ValueError:
            rgb = []
        if len(rgb) != 3 or not all(0 <= x <= 1 for x in rgb):
            raise ValueError(f"vtype {self.id}: color must be three numbers in [0, 1] as 'r,g,b' (e.g. '1,0.6,0'), "
                             f"got {self.color!r}")

    def to_xml(self) -> str:
        """The `<vType>` element for a SUMO route file."""
        attrs = {
            "id": self.id,
            "length": self.length_m,
            "minGap": self.min_gap_m,
            "accel": self.accel_mps2,
            "decel": self.decel_mps2,
            "emergencyDecel": self.emergency_decel_mps2,
            "tau": self.tau_s,
            "sigma": self.sigma,
            "maxSpeed": self.max_speed_mps,
            "speedFactor": self.speed_factor,
            "speedDev": self.speed_dev,
            "carFollowModel": self.car_follow_model,
            "laneChangeModel": self.lane_change_model,
            "color": self.color,
        }
        body = " ".join(f"{k}={quoteattr(str(v))}" for k, v in attrs.items())
        return f"<vType {body}/>"
