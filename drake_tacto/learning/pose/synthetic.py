"""Toy runs in the run format, for tests and smoke runs of the pipeline.

This is **not** a model of the gripper: the yaw is a sum of slow sinusoids around 90°
(at most ±0.35 rad), and each module's channels are smooth nonlinear
functions of the yaw and its rate plus noise, on jittered clocks at the thesis' rates.
The Drake simulation generates the real synthetic datasets.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from drake_tacto.learning.pose.dataset import ModuleStreams, RunRecord, write_run

#: (name, diameter [m]) of the thesis' three cylinders.
THESIS_OBJECTS: tuple[tuple[str, float], ...] = (
    ("cyl57", 0.057),
    ("cyl65", 0.065),
    ("cyl80", 0.080),
)


def jittered_clock(rng: np.random.Generator, rate_hz: float, duration_s: float) -> np.ndarray:
    """Strictly increasing sample times [s] at about ``rate_hz`` with 5 % period jitter."""
    n = max(int(duration_s * rate_hz), 2)
    periods = (1.0 + 0.05 * rng.standard_normal(n)).clip(0.5, 1.5) / rate_hz
    return rng.uniform(0.0, 1.0 / rate_hz) + np.concatenate([[0.0], np.cumsum(periods[1:])])


def synthetic_run(
    seed: int,
    *,
    n_modules: int = 4,
    duration_s: float = 30.0,
    camera_hz: float = 29.95,
    baro_hz: float = 402.19,
    marg_hz: float = 973.5,
    object_name: str = "cyl65",
    diameter_m: float = 0.065,
    run_index: int = 0,
) -> RunRecord:
    """One toy run (rates in Hz, duration in s); deterministic in ``seed``."""
    rng = np.random.default_rng(seed)
    freqs = rng.uniform(0.05, 0.4, 3)
    amps = rng.dirichlet(np.ones(3)) * 0.35
    phases = rng.uniform(0, 2 * np.pi, 3)

    def yaw(t: np.ndarray) -> np.ndarray:
        return np.pi / 2 + (amps * np.sin(2 * np.pi * freqs * t[:, None] + phases)).sum(axis=1)

    def yaw_rate(t: np.ndarray) -> np.ndarray:
        arg = 2 * np.pi * freqs * t[:, None] + phases
        return (amps * 2 * np.pi * freqs * np.cos(arg)).sum(axis=1)

    size = diameter_m / 0.065
    modules = []
    for i in range(n_modules):
        phi = i * np.pi / 2 + rng.normal(0, 0.1)
        gain = rng.uniform(0.8, 1.2) * size
        tb = jittered_clock(rng, baro_hz, duration_s)
        contact = np.tanh(3 * gain * (yaw(tb) - np.pi / 2) * np.cos(phi) + 0.3 * np.sin(phi))
        counts = np.round(512 + 90 * contact + 3 * rng.standard_normal(len(tb))).clip(0, 1023)
        tm = jittered_clock(rng, marg_hz, duration_s)
        dy = yaw(tm) - np.pi / 2
        lean = np.tanh(2 * gain * dy + phi)
        acc = np.column_stack([1.5 * lean, 0.8 * np.sin(phi) * lean, 9.81 - 0.2 * lean**2])
        gyro = yaw_rate(tm)[:, None] * np.array([0.1, 0.2, 0.95]) * gain
        turn = 0.6 * gain * dy + phi
        mag = 0.45 * np.column_stack([np.cos(turn), np.sin(turn), 0.3 + 0 * turn])
        modules.append(
            ModuleStreams(
                baro_t_s=tb,
                baro_counts=counts,
                marg_t_s=tm,
                acc_m_s2=acc + 0.05 * rng.standard_normal(acc.shape),
                gyro_rad_s=gyro + 0.01 * rng.standard_normal(gyro.shape),
                mag_gauss=mag + 0.01 * rng.standard_normal(mag.shape),
            )
        )
    tc = jittered_clock(rng, camera_hz, duration_s)
    meta = {
        "seed": seed,
        "object": {"name": object_name, "diameter_m": diameter_m},
        "run_index": run_index,
        "source": "sim",
        "config": {"generator": "drake_tacto.learning.pose.synthetic", "duration_s": duration_s},
    }
    yaw_cam = yaw(tc) + 0.005 * rng.standard_normal(len(tc))
    return RunRecord(tc, yaw_cam, modules, meta)


def write_synthetic_dataset(
    out_dir: str | os.PathLike[str],
    *,
    objects: tuple[tuple[str, float], ...] = THESIS_OBJECTS,
    runs_per_object: int = 5,
    seed: int = 0,
    duration_s: float = 30.0,
    n_modules: int = 4,
) -> list[Path]:
    """Write ``runs_per_object`` toy runs per object as ``run{k:02d}_{object}.npz``.

    File names sort by run index first, so the time-ordered concatenation interleaves objects.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for k in range(runs_per_object):
        for j, (name, diameter) in enumerate(objects):
            record = synthetic_run(
                seed * 1000 + k * len(objects) + j,
                n_modules=n_modules,
                duration_s=duration_s,
                object_name=name,
                diameter_m=diameter,
                run_index=k,
            )
            paths.append(write_run(out_dir / f"run{k:02d}_{name}.npz", record))
    return paths
