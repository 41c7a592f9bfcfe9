"""The settings of episodic future thinking: the modes an agent can think ahead in, the horizon, and the budget of
the online character inference (window, re-estimation interval, estimator), with one check per field."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from character_rl.inference.estimator import PAPER_WINDOW, EstimatorConfig

MODES: tuple[str, ...] = ("none", "oracle", "inferred", "fce")
"""How an agent acts: ``none`` the policy on its observation; with foresight, its neighbours' characters taken as
``oracle`` the true ones, ``inferred`` the online estimates, ``fce`` its own (everyone like itself, FCE-EFT)."""

COLD_ESTIMATOR = EstimatorConfig(restarts=2, start_grid=3, iterations=300)
"""A vehicle's first estimate (no earlier one to start from): the batched estimator, 2 restarts from the best of a
3^3 grid, at most 300 Adam steps (the later ones are warm-started from it)."""


@dataclass(frozen=True)
class EftConfig:
    """Foresight and online inference. The defaults fit the paper's protocol into well under 2 hours on a 2-core
    machine (``benchmarks/eft_step.py``; ``docs/eft.md``).

    ``horizon``: steps of D predicted (the paper: 1). ``safety``: the other vehicles' predicted actions pass the
    env's safety layer before D (False: D alone, the paper's model, in which a predicted lane change into an
    occupied lane happens). Online inference (mode ``inferred``): every ``every`` env
    steps the characters of every vehicle an inferring agent has seen are estimated from the last ``window``
    observation-action pairs of each (default and most: the paper's N,
    :data:`~character_rl.inference.estimator.PAPER_WINDOW`), once the vehicle has ``estimator.min_samples`` of
    them: a vehicle's first estimate by the batched estimator with ``estimator``'s budget, every later one
    warm-started from the last, ``warm_iterations`` Adam steps of size ``warm_lr`` (scaled character units,
    C = [-1, 1]^3) on the same likelihood, the best point kept.
    """

    horizon: int = 1
    safety: bool = False
    window: int = PAPER_WINDOW
    every: int = 100
    warm_iterations: int = 10
    warm_lr: float = 0.02
    estimator: EstimatorConfig = field(default_factory=lambda: COLD_ESTIMATOR)

    def __post_init__(self) -> None:
        if not isinstance(self.safety, bool):
            raise ValueError(f"eft.safety: must be true or false, got {self.safety!r}")
        for name, low in (("horizon", 1), ("every", 1), ("warm_iterations", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"eft.{name}: must be an integer >= {low}, got {value!r}")
        low = self.estimator.min_samples
        if isinstance(self.window, bool) or not isinstance(self.window, int) or not low <= self.window <= PAPER_WINDOW:
            raise ValueError(f"eft.window: must be an integer in [{low}, {PAPER_WINDOW}] (estimator.min_samples to "
                             f"the paper's N), got {self.window!r}")
        if not (isinstance(self.warm_lr, int | float) and 0 < self.warm_lr < math.inf):
            raise ValueError(f"eft.warm_lr: must be a finite number > 0, got {self.warm_lr!r}")
        if self.estimator.window is not None:
            raise ValueError(f"eft.estimator.window: must be None (the window is eft.window), got "
                             f"{self.estimator.window}")


def check_modes(modes: tuple[str, ...] | list[str], field_name: str = "modes") -> None:
    """One ValueError naming ``field_name`` unless every mode is one of :data:`MODES`."""
    if bad := [m for m in modes if m not in MODES]:
        raise ValueError(f"{field_name}: each must be one of {', '.join(MODES)}; got {', '.join(map(repr, bad))}")
