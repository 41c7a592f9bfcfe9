"""A trajectory table's rows as contiguous series, one per run of one vehicle's consecutive steps, and what
the state smoothers share about them: the integrated acceleration and the robust noise scale."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

MAD_TO_STD = 1.482602218505602  # std of a normal over its median absolute deviation
NOISE_FLOOR = 1e-6  # least observation noise std (scaled units): keeps covariances and weights finite


@dataclass(frozen=True)
class Series:
    """The table's rows as padded series [T, S] (one column per contiguous run of one vehicle's steps in one
    trip):
    row ``order[i]`` sits at step ``pos[i]`` of series ``series[i]``; ``valid`` [T, S] marks real rows,
    ``first`` [T, S] each series' first row and the padding."""

    order: np.ndarray
    series: np.ndarray
    pos: np.ndarray
    valid: np.ndarray

    @classmethod
    def of(cls, df: pd.DataFrame) -> Series:
        vehicle = pd.factorize(df["vehicle_id"])[0]
        if "trip" in df.columns:  # each trip its own series
            vehicle = pd.factorize(pd.MultiIndex.from_arrays([vehicle, df["trip"].to_numpy()]))[0]
        episode, step = df["episode"].to_numpy(), df["step"].to_numpy()
        order = np.lexsort((step, vehicle, episode))
        episode, vehicle, step = episode[order], vehicle[order], step[order]
        new = np.ones(len(order), dtype=bool)
        new[1:] = (episode[1:] != episode[:-1]) | (vehicle[1:] != vehicle[:-1]) | (step[1:] != step[:-1] + 1)
        series = np.cumsum(new) - 1
        pos = np.arange(len(order)) - np.flatnonzero(new)[series]
        valid = np.zeros((int(pos.max()) + 1, int(series.max()) + 1), dtype=bool)
        valid[pos, series] = True
        return cls(order, series, pos, valid)

    @property
    def first(self) -> np.ndarray:
        first = ~self.valid
        first[0] = True
        return first

    def pad(self, values: np.ndarray) -> np.ndarray:
        """Per-row values [rows, ...] in table order -> [T, S, ...] (zeros in the padding)."""
        out = np.zeros((*self.valid.shape, *values.shape[1:]), dtype=values.dtype)
        out[self.pos, self.series] = values[self.order]
        return out

    def unpad(self, padded: np.ndarray, into: np.ndarray) -> None:
        """Write ``padded`` [T, S, ...] back into the per-row array ``into`` [rows, ...] in table order."""
        into[self.order] = padded[self.pos, self.series]

    def per_row(self, padded: np.ndarray) -> np.ndarray:
        """``padded`` [T, S, ...] as a new per-row array [rows, ...] in table order."""
        out = np.empty((len(self.order), *padded.shape[2:]), dtype=padded.dtype)
        self.unpad(padded, out)
        return out

    def row_series(self) -> np.ndarray:
        """The series of each row [rows], in table order."""
        out = np.empty(len(self.order), dtype=np.int64)
        out[self.order] = self.series
        return out


def integrated(accel: np.ndarray, dt: float) -> np.ndarray:
    """The speed change (m/s) from a padded series' first step to each step [T, S]: the sum of the observed
    accelerations [T, S] (m/s^2) of the steps before, times ``dt`` (s)."""
    out = np.zeros_like(accel)
    out[1:] = np.cumsum(accel[:-1] * dt, axis=0)
    return out
