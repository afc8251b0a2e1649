"""Fixed-size vector layout for blocks of asynchronous sensor samples.

Drake ports have fixed sizes, but a sensor sampled at its own jittered rate produces a
varying number of samples per update period. A *sample block* carries, for each of
``n_modules`` modules, up to ``max_samples`` samples of ``n_channels`` channels plus the
number of valid samples. Channel 0 is always the sample timestamp in seconds
(simulation time); unused rows are NaN.

Flat layout (length ``n_modules * (1 + max_samples * n_channels)``)::

    [count_0, ..., count_{n-1}, data_0 (max_samples x n_channels, row-major), data_1, ...]

Standard channel sets:

- MARG (``MARG_CHANNELS``): t_s, acc_x..z [m/s²], gyro_x..z [rad/s], mag_x..z [gauss],
  all expressed in the MARG chip frame C.
- Barometer (``BARO_CHANNELS``): t_s, counts (10-bit ADC code), pressure_kPa.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MARG_CHANNELS: tuple[str, ...] = (
    "t_s", "acc_x", "acc_y", "acc_z", "gyro_x", "gyro_y", "gyro_z", "mag_x", "mag_y", "mag_z",
)
BARO_CHANNELS: tuple[str, ...] = ("t_s", "counts", "pressure_kPa")


@dataclass(frozen=True)
class BlockLayout:
    """Shape of a sample block: modules x samples x channels, plus per-module counts."""

    n_modules: int
    max_samples: int
    n_channels: int

    @property
    def size(self) -> int:
        """Length of the flat vector."""
        return self.n_modules * (1 + self.max_samples * self.n_channels)

    def empty(self) -> np.ndarray:
        """A flat block with zero samples in every module."""
        flat = np.full(self.size, np.nan)
        flat[: self.n_modules] = 0.0
        return flat

    def pack(self, counts: np.ndarray, data: np.ndarray) -> np.ndarray:
        """Flatten ``counts`` (n_modules,) and ``data`` (n_modules, max_samples, n_channels)."""
        return np.concatenate([np.asarray(counts, dtype=float), np.asarray(data, float).ravel()])

    def unpack(self, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of :meth:`pack`: returns (counts as int array, data view)."""
        flat = np.asarray(flat)
        if flat.shape != (self.size,):
            raise ValueError(f"sample block has length {flat.shape}, expected ({self.size},)")
        counts = flat[: self.n_modules].astype(np.int64)
        data = flat[self.n_modules :].reshape(self.n_modules, self.max_samples, self.n_channels)
        return counts, data

    def samples(self, flat: np.ndarray, module: int) -> np.ndarray:
        """The valid samples of one module, shape (count, n_channels)."""
        counts, data = self.unpack(flat)
        return data[module, : counts[module]]
