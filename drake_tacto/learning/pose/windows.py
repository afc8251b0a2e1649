"""Sliding windows over aligned runs, and the train-fold standardizer.

Each camera label gets its own sample row plus the ``window - 1`` rows before it (thesis
pre-processing algorithm). Windows never cross a run boundary: a label with fewer than
``window - 1`` rows of history in its run is dropped and counted. Windows are kept lazily
as the index of their last row into the concatenated sample matrix, so overlapping
windows share memory; :meth:`WindowSet.gather` materialises a batch.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from drake_tacto.learning.pose.align import AlignedRun


@dataclass(frozen=True)
class WindowSet:
    """Labelled windows over runs concatenated in time order.

    Attributes:
        samples: (R, F) float32 sample rows of all runs, run after run.
        run_start: (n_runs + 1,) first row of each run in ``samples`` (last entry R).
        run_names: name of each run.
        feature_names: names of the F columns.
        window: rows per window.
        end_row: (N,) row of each label in ``samples`` (the window's last row).
        y: (N,) yaw labels [rad].
        run_id: (N,) run of each label.
        label_t_s: (N,) label times [s] within their run.
        n_dropped: labels dropped per run name for lack of history.
    """

    samples: np.ndarray
    run_start: np.ndarray
    run_names: tuple[str, ...]
    feature_names: tuple[str, ...]
    window: int
    end_row: np.ndarray
    y: np.ndarray
    run_id: np.ndarray
    label_t_s: np.ndarray
    n_dropped: dict[str, int]

    def __len__(self) -> int:
        return len(self.end_row)

    @property
    def n_features(self) -> int:
        """Features per row."""
        return self.samples.shape[1]

    @property
    def start_row(self) -> np.ndarray:
        """(N,) first row of each window."""
        return self.end_row - (self.window - 1)

    def gather(self, index: np.ndarray | None = None) -> np.ndarray:
        """Windows ``index`` (all when None) as an (n, window, F) float32 array, oldest row first."""
        end = self.end_row if index is None else self.end_row[index]
        rows = end[:, None] + np.arange(1 - self.window, 1)
        return self.samples[rows]

    def flat(self, index: np.ndarray | None = None) -> np.ndarray:
        """Windows flattened to (n, window * F) rows for the linear models."""
        windows = self.gather(index)
        return windows.reshape(len(windows), -1)

    def covered_rows(self, index: np.ndarray | None = None) -> np.ndarray:
        """Sorted unique rows that the windows ``index`` read."""
        end = self.end_row if index is None else self.end_row[index]
        mask = np.zeros(len(self.samples) + 1, dtype=np.int64)
        np.add.at(mask, end - (self.window - 1), 1)
        np.add.at(mask, end + 1, -1)
        return np.flatnonzero(np.cumsum(mask)[:-1] > 0)

    def select(self, index: np.ndarray) -> WindowSet:
        """The windows ``index`` (same samples)."""
        return dataclasses.replace(
            self,
            end_row=self.end_row[index],
            y=self.y[index],
            run_id=self.run_id[index],
            label_t_s=self.label_t_s[index],
        )

    def with_samples(self, samples: np.ndarray) -> WindowSet:
        """The same windows over a transformed sample matrix of the same shape."""
        if samples.shape != self.samples.shape:
            raise ValueError(f"samples of shape {samples.shape}, expected {self.samples.shape}")
        return dataclasses.replace(self, samples=samples)


def make_windows(runs: Sequence[AlignedRun], window: int) -> WindowSet:
    """Windows of ``window`` rows ending at every label of ``runs`` (in the given order).

    Raises ValueError if ``window`` is not positive, if a run has fewer rows than
    ``window``, or if the runs' features differ.
    """
    if window < 1:
        raise ValueError(f"window must be a positive number of rows, got {window}")
    if not runs:
        raise ValueError("make_windows needs at least one run")
    names = runs[0].feature_names
    parts: dict[str, list[Any]] = {"end": [], "y": [], "run": [], "t": []}
    run_start = [0]
    n_dropped: dict[str, int] = {}
    for k, run in enumerate(runs):
        if run.feature_names != names:
            raise ValueError(f"run {run.name} has features {run.feature_names}, expected {names}")
        if window > run.n_rows:
            raise ValueError(
                f"window of {window} rows is longer than run {run.name} ({run.n_rows} rows)"
            )
        keep = run.label_row >= window - 1
        n_dropped[run.name] = int((~keep).sum())
        parts["end"].append(run.label_row[keep] + run_start[-1])
        parts["y"].append(run.label_yaw_rad[keep])
        parts["run"].append(np.full(int(keep.sum()), k))
        parts["t"].append(run.label_t_s[keep])
        run_start.append(run_start[-1] + run.n_rows)
    return WindowSet(
        samples=np.concatenate([r.samples for r in runs]).astype(np.float32),
        run_start=np.asarray(run_start, dtype=np.int64),
        run_names=tuple(r.name for r in runs),
        feature_names=names,
        window=window,
        end_row=np.concatenate(parts["end"]).astype(np.int64),
        y=np.concatenate(parts["y"]).astype(np.float64),
        run_id=np.concatenate(parts["run"]).astype(np.int64),
        label_t_s=np.concatenate(parts["t"]).astype(np.float64),
        n_dropped=n_dropped,
    )


@dataclass(frozen=True)
class Standardizer:
    """Per-channel standardisation N = (X - mean) / std (thesis eq. "standardizing").

    Fit it on the training fold's rows only. Channels whose std is below ``min_std`` (in
    the channel's unit) are only centred (std set to 1).
    """

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, rows: np.ndarray, min_std: float = 1e-8) -> Standardizer:
        """Fit on an (n, F) array of sample rows."""
        rows = np.asarray(rows, dtype=np.float64)
        if rows.ndim != 2 or len(rows) == 0:
            raise ValueError(f"Standardizer.fit needs a non-empty (n, F) array, got {rows.shape}")
        std = rows.std(axis=0)
        return cls(mean=rows.mean(axis=0), std=np.where(std < min_std, 1.0, std))

    @classmethod
    def fit_windows(cls, windows: WindowSet) -> Standardizer:
        """Fit on the rows that the windows read (each row once)."""
        return cls.fit(windows.samples[windows.covered_rows()])

    def transform(self, x: np.ndarray) -> np.ndarray:
        """Standardise an array whose last axis is the F channels; returns float32."""
        return ((np.asarray(x, dtype=np.float64) - self.mean) / self.std).astype(np.float32)

    def apply(self, windows: WindowSet) -> WindowSet:
        """The same windows over standardised samples."""
        return windows.with_samples(self.transform(windows.samples))
