"""Every knob of the environment in one frozen dataclass, :class:`EnvConfig`, checked when made: one clear error per
bad value, naming the field and what it allows. The engines (:mod:`character_rl.env.core`,
:mod:`character_rl.env.network`) and the envs read it; training configs and policy files hold it as plain data."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from character_rl.env.backend import BACKENDS
from character_rl.env.layout import CharacterSpace, policy_input_dim
from character_rl.env.reward import RewardConfig
from character_rl.env.safety import SafetyConfig
from character_rl.scenario.population import (
    AGENT_VTYPE,
    BACKGROUND_VTYPE,
    RUNTIME_VTYPE_BASES,
    AgentGroup,
    BackgroundGroup,
    Population,
)


@dataclass(frozen=True)
class EnvConfig:
    """Every knob of the environment, with the SPEC's defaults (units in the names)."""

    scenario: str | None = None  # scenario folder; None = the shipped default ring
    n_agents: int = 21
    background: tuple[BackgroundGroup, ...] = ()
    episode_steps: int = 3000
    step_length_s: float = 0.1
    v_max_mps: float = 10.0
    v_target_mps: float = 3.5
    sensing_range_m: float | None = None  # None = the ring's circumference (a roundabout's: its circulating ring's)
    laps: int = 0  # roundabout trips: extra full circles before the exit (RoundaboutScenario.check: 0..MAX_LAPS)
    lane_change_W: int = 1
    character_space: CharacterSpace = field(default_factory=CharacterSpace)
    reward: RewardConfig = field(default_factory=RewardConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    # SUMO's own checks on the agents (speed mode 25, lane-change mode 512, sim/session.py): None = with the safety
    # layer (on when it is on, off when it is off); False with the layer on leaves the layer alone to keep the
    # agents safe (the test of the layer apart from SUMO), True with it off keeps SUMO's checks without the layer
    sumo_checks: bool | None = None
    initial_speed_mps: float = 0.0
    observation_noise_std: float = 0.0  # sensor noise on the agents' scaled observations (see RingTraffic)
    route_inputs: bool = False  # the policy input gains the two route inputs (env/route.py): 20 numbers, not 18
    backend: str = "auto"  # where SUMO runs: env/backend.py's BACKENDS (auto: libsumo here if free, else a child)
    seed: int = 0  # the envs' first reset without a seed; training seeds every episode from its run seed

    def __post_init__(self) -> None:
        if self.n_agents < 1:
            raise ValueError(f"n_agents: must be >= 1, got {self.n_agents}")
        if self.episode_steps < 1:
            raise ValueError(f"episode_steps: must be >= 1, got {self.episode_steps}")
        if self.seed < 0:
            raise ValueError(f"seed: must be an integer >= 0, got {self.seed}")
        for name in ("step_length_s", "v_max_mps", "v_target_mps"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)}")
        if not self.observation_noise_std >= 0:
            raise ValueError(f"observation_noise_std: must be >= 0, got {self.observation_noise_std}")
        if self.sensing_range_m is not None and not (0 < self.sensing_range_m < math.inf):
            raise ValueError(f"sensing_range_m: must be a finite distance > 0 m, or None for the ring's "
                             f"circumference; got {self.sensing_range_m}")
        if not 0 <= self.initial_speed_mps <= self.v_max_mps:
            raise ValueError(f"initial_speed_mps: must be in [0, v_max_mps = {self.v_max_mps}], "
                             f"got {self.initial_speed_mps}")
        if self.v_target_mps > self.v_max_mps:
            raise ValueError(f"v_target_mps: must be <= v_max_mps ({self.v_max_mps}), got {self.v_target_mps}")
        if not isinstance(self.route_inputs, bool):
            raise ValueError(f"route_inputs: must be true or false, got {self.route_inputs!r}")
        if isinstance(self.laps, bool) or not isinstance(self.laps, int) or self.laps < 0:
            raise ValueError(f"laps: must be an integer >= 0 (extra circles per roundabout trip), got {self.laps!r}")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend: must be one of {', '.join(map(repr, BACKENDS))}, got {self.backend!r}")
        self._check_background()
        self.population()  # one vType per id
        if self.lane_change_W != 1:
            # the actor's tanh lane output spans [-1, 1], whose bins for W >= 2 are still only -1, 0, +1
            raise ValueError(f"lane_change_W: only 1 is supported (one lane per step, the paper's setting), got "
                             f"{self.lane_change_W}")

    @property
    def policy_input_dim(self) -> int:
        """The numbers in the agents' policy input: 18, or 20 with ``route_inputs``."""
        return policy_input_dim(self.route_inputs)

    @property
    def sumo_checks_on(self) -> bool:
        """Whether SUMO keeps its safe-speed and lane-change gap checks on the agents (``sumo_checks``)."""
        return self.safety.enabled if self.sumo_checks is None else self.sumo_checks

    def population(self) -> Population:
        """Who drives; the agents' vType follows v_max and the safety layer (SUMO's backstop keeps the layer's own
        rule, and placement spaces the agents by the layer's min gap)."""
        s = self.safety
        agent = replace(AGENT_VTYPE, max_speed_mps=self.v_max_mps, min_gap_m=s.min_gap_m, decel_mps2=s.decel_mps2,
                        emergency_decel_mps2=s.emergency_decel_mps2, tau_s=s.reaction_time_s)
        return Population(agents=(AgentGroup(self.n_agents),),
                          background=self.background, agent_vtype=agent)

    def _check_background(self) -> None:
        """What the env can make of each background vType: it defines them in the running SUMO as copies of the
        scenario's IDM or Krauss type (whose lane-change model, LC2013, they keep), under ids of their own, and
        starts every car at ``initial_speed_mps``."""
        for i, g in enumerate(self.background):
            vt, name = g.vtype, f"background[{i}].vtype"
            if vt.car_follow_model not in RUNTIME_VTYPE_BASES:
                raise ValueError(f"{name}.car_follow_model: the env drives IDM or Krauss background cars, got "
                                 f"{vt.car_follow_model!r} (other models: write them into a scenario's routes file)")
            if vt.lane_change_model != "LC2013":
                raise ValueError(f"{name}.lane_change_model: the env's background cars change lanes by LC2013, got "
                                 f"{vt.lane_change_model!r}")
            if vt.id in (AGENT_VTYPE.id, BACKGROUND_VTYPE.id) and vt != BACKGROUND_VTYPE:
                raise ValueError(f"{name}.id: {vt.id!r} is the scenario's own type, which SUMO already knows (its "
                                 "fields would be ignored); give the type another id")
            if g.count and self.initial_speed_mps > vt.max_speed_mps:
                raise ValueError(f"initial_speed_mps: must be at most every background car's max_speed_mps "
                                 f"({name}: {vt.max_speed_mps:g}), got {self.initial_speed_mps:g}")
