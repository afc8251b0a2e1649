"""Run file format for the in-hand yaw dataset: one ``.npz`` file per run.

A run is one grasp during which the object is turned in the hand. The file is a plain
numpy ``.npz`` archive (a zip of ``.npy`` arrays, no pickled objects; read it with
``np.load(path, allow_pickle=False)``). All arrays are float64; times are seconds on one
clock shared by every stream of the run (simulation time, or recording time minus the
first sample's time for real data).

Keys (``F`` camera frames, ``Nb`` barometer and ``Nm`` MARG samples of module ``i``)::

    camera/t_s              (F,)    frame times [s], strictly increasing
    camera/yaw_rad          (F,)    top-view object angle [rad], clockwise from the camera
                                    x axis; pi/2 (90 deg) at rest
    m{i}/baro/t_s           (Nb,)   barometer sample times [s], strictly increasing
    m{i}/baro/counts        (Nb,)   MPL115A2 10-bit ADC code (0..1023, stored as float;
                                    imported pressures in kPa map to fractional codes)
    m{i}/marg/t_s           (Nm,)   MARG sample times [s], strictly increasing
    m{i}/marg/acc_m_s2      (Nm, 3) accelerometer [m/s²], MARG chip frame C
    m{i}/marg/gyro_rad_s    (Nm, 3) gyroscope [rad/s], frame C
    m{i}/marg/mag_gauss     (Nm, 3) magnetometer [gauss], frame C
    meta_json               ()      0-d unicode array holding a JSON object

for every module ``i`` in ``0 .. n_modules-1``. No other keys are allowed. Every stream
has at least one sample and no NaN or infinite value.

``meta_json`` keys: ``n_modules`` (int, required, equals the number of ``m{i}`` groups),
``source`` (``"sim"`` or ``"real"``, required), and by convention ``seed`` (int or null),
``object`` (``{"name": str, "diameter_m": float}``), ``run_index`` (int), ``config``
(the generating configuration or importer settings, a JSON object), ``format_version``
(written as :data:`FORMAT_VERSION`).

Files are written atomically (:func:`atomic_write`): an existing file is never replaced by
a partial one.
"""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drake_tacto.io import atomic_write, open_npz

FORMAT_VERSION = 1
SOURCES = ("sim", "real")
META_KEY = "meta_json"
CAMERA_T_KEY = "camera/t_s"
CAMERA_YAW_KEY = "camera/yaw_rad"
BARO_MAX_COUNTS = 1023.0
"""Largest 10-bit barometer code."""

#: ModuleStreams field -> (key suffix under ``m{i}/``, trailing shape, timeline field).
MODULE_STREAMS: dict[str, tuple[str, tuple[int, ...], str]] = {
    "baro_t_s": ("baro/t_s", (), "baro_t_s"),
    "baro_counts": ("baro/counts", (), "baro_t_s"),
    "marg_t_s": ("marg/t_s", (), "marg_t_s"),
    "acc_m_s2": ("marg/acc_m_s2", (3,), "marg_t_s"),
    "gyro_rad_s": ("marg/gyro_rad_s", (3,), "marg_t_s"),
    "mag_gauss": ("marg/mag_gauss", (3,), "marg_t_s"),
}


class RunFormatError(ValueError):
    """A run file or record that does not follow the format; the message names file and key."""


@dataclass
class ModuleStreams:
    """The barometer and MARG streams of one tactile module (units in the field names)."""

    baro_t_s: np.ndarray
    baro_counts: np.ndarray
    marg_t_s: np.ndarray
    acc_m_s2: np.ndarray
    gyro_rad_s: np.ndarray
    mag_gauss: np.ndarray


@dataclass
class RunRecord:
    """One run: camera labels, per-module sensor streams and the JSON metadata."""

    camera_t_s: np.ndarray
    camera_yaw_rad: np.ndarray
    modules: list[ModuleStreams]
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def n_modules(self) -> int:
        """Number of tactile modules."""
        return len(self.modules)


def module_key(module: int, stream: str) -> str:
    """Archive key of a module stream, e.g. ``module_key(2, "baro_counts") == "m2/baro/counts"``."""
    return f"m{module}/{MODULE_STREAMS[stream][0]}"


def run_keys(n_modules: int) -> list[str]:
    """Every key a run file with ``n_modules`` modules holds, in file order."""
    keys = [CAMERA_T_KEY, CAMERA_YAW_KEY]
    keys += [module_key(i, s) for i in range(n_modules) for s in MODULE_STREAMS]
    return keys + [META_KEY]


def _arrays(record: RunRecord) -> dict[str, np.ndarray]:
    """The record's arrays keyed by archive key (no metadata)."""
    out = {CAMERA_T_KEY: record.camera_t_s, CAMERA_YAW_KEY: record.camera_yaw_rad}
    for i, module in enumerate(record.modules):
        for stream in MODULE_STREAMS:
            out[module_key(i, stream)] = getattr(module, stream)
    return out


def _check_stream(
    source: str, key: str, value: np.ndarray, trailing: tuple[int, ...]
) -> np.ndarray:
    """Shape, dtype and finiteness of one array; returns it as float64."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise RunFormatError(f"{source}: key '{key}' is not numeric ({err})") from None
    if arr.ndim != 1 + len(trailing) or arr.shape[1:] != trailing:
        expected = "(N" + "".join(f", {d}" for d in trailing) + ")"
        raise RunFormatError(f"{source}: key '{key}' has shape {arr.shape}, expected {expected}")
    if arr.shape[0] == 0:
        raise RunFormatError(f"{source}: key '{key}' is empty")
    bad = ~np.isfinite(arr)
    if bad.any():
        index = int(np.argwhere(bad)[0][0])
        kind = "a NaN" if np.isnan(arr[index]).any() else "an infinite value"
        raise RunFormatError(f"{source}: key '{key}' holds {kind} at sample {index}")
    return arr


def _check_counts(source: str, key: str, counts: np.ndarray) -> None:
    """Barometer codes must lie in the 10-bit range."""
    bad = (counts < 0) | (counts > BARO_MAX_COUNTS)
    if bad.any():
        index = int(np.argmax(bad))
        raise RunFormatError(f"{source}: key '{key}' holds {float(counts[index])!r} at sample {index}, "
                             f"outside the 10-bit code range 0..{BARO_MAX_COUNTS:g}")


def _check_timeline(source: str, key: str, t_s: np.ndarray) -> None:
    """Timestamps must be strictly increasing."""
    steps = np.diff(t_s)
    if (steps <= 0).any():
        index = int(np.argmax(steps <= 0)) + 1
        raise RunFormatError(
            f"{source}: key '{key}' is not strictly increasing at index {index} "
            f"({t_s[index - 1]!r} s then {t_s[index]!r} s)"
        )


def _check_meta(source: str, meta: Any, n_modules: int) -> dict[str, Any]:
    if not isinstance(meta, dict):
        raise RunFormatError(f"{source}: key '{META_KEY}' must hold a JSON object")
    if meta.get("n_modules") != n_modules:
        raise RunFormatError(
            f"{source}: key '{META_KEY}' has n_modules={meta.get('n_modules')!r} but the "
            f"run holds {n_modules} module stream groups"
        )
    if meta.get("source") not in SOURCES:
        raise RunFormatError(
            f"{source}: key '{META_KEY}' has source={meta.get('source')!r}, expected one of {SOURCES}"
        )
    return meta


def validate_record(record: RunRecord, source: str = "<record>") -> RunRecord:
    """Check a record against the format; returns a copy with float64 arrays.

    Raises :class:`RunFormatError` (a ``ValueError``) naming ``source`` and the key.
    """
    if record.n_modules < 1:
        raise RunFormatError(f"{source}: a run needs at least one module")
    arrays = _arrays(record)
    checked: dict[str, np.ndarray] = {}
    checked[CAMERA_T_KEY] = _check_stream(source, CAMERA_T_KEY, arrays[CAMERA_T_KEY], ())
    checked[CAMERA_YAW_KEY] = _check_stream(source, CAMERA_YAW_KEY, arrays[CAMERA_YAW_KEY], ())
    _check_timeline(source, CAMERA_T_KEY, checked[CAMERA_T_KEY])
    pairs = [(CAMERA_YAW_KEY, CAMERA_T_KEY)]
    for i in range(record.n_modules):
        for stream, (_, trailing, timeline) in MODULE_STREAMS.items():
            key = module_key(i, stream)
            checked[key] = _check_stream(source, key, arrays[key], trailing)
            if stream == "baro_counts":
                _check_counts(source, key, checked[key])
            if stream == timeline:
                _check_timeline(source, key, checked[key])
            else:
                pairs.append((key, module_key(i, timeline)))
    for key, timeline in pairs:
        if len(checked[key]) != len(checked[timeline]):
            raise RunFormatError(
                f"{source}: key '{key}' has {len(checked[key])} samples but '{timeline}' "
                f"has {len(checked[timeline])}"
            )
    meta = _check_meta(source, dict(record.meta), record.n_modules)
    modules = [
        ModuleStreams(**{s: checked[module_key(i, s)] for s in MODULE_STREAMS})
        for i in range(record.n_modules)
    ]
    return RunRecord(checked[CAMERA_T_KEY], checked[CAMERA_YAW_KEY], modules, meta)


def write_run(path: str | os.PathLike[str], record: RunRecord, *, compress: bool = False) -> Path:
    """Validate ``record`` and write it atomically to ``path`` (``.npz``); returns the path.

    ``meta["n_modules"]`` and ``meta["format_version"]`` are filled in. An invalid record
    raises :class:`RunFormatError` before anything is written.
    """
    path = Path(path)
    meta = {**record.meta, "n_modules": record.n_modules, "format_version": FORMAT_VERSION}
    checked = validate_record(
        RunRecord(record.camera_t_s, record.camera_yaw_rad, record.modules, meta), str(path)
    )
    arrays = _arrays(checked)
    try:
        arrays[META_KEY] = np.array(json.dumps(checked.meta, sort_keys=True))
    except TypeError as err:  # e.g. a numpy scalar in meta
        raise RunFormatError(f"{path}: key '{META_KEY}': meta must be plain JSON ({err})") from None
    save = np.savez_compressed if compress else np.savez
    atomic_write(path, lambda f: save(f, **arrays))
    return path


def read_run(path: str | os.PathLike[str]) -> RunRecord:
    """Read and validate one run file; raises :class:`RunFormatError` naming file and key."""
    path = Path(path)
    if not path.is_file():
        raise RunFormatError(f"{path}: run file not found")
    try:
        return _read_run(path)
    except (OSError, EOFError, zipfile.BadZipFile, ValueError) as err:
        if isinstance(err, RunFormatError):
            raise
        raise RunFormatError(f"{path}: not a readable npz run file ({err})") from None


def _read_run(path: Path) -> RunRecord:
    with open_npz(path) as archive:
        files = set(archive.files)
        if META_KEY not in files:
            raise RunFormatError(f"{path}: missing key '{META_KEY}'")
        try:
            meta = json.loads(str(archive[META_KEY][()]))
        except json.JSONDecodeError as err:
            raise RunFormatError(f"{path}: key '{META_KEY}' is not valid JSON ({err})") from None
        n_modules = meta.get("n_modules") if isinstance(meta, dict) else None
        if not isinstance(n_modules, int) or n_modules < 1:
            raise RunFormatError(f"{path}: key '{META_KEY}' lacks a positive integer n_modules")
        expected = run_keys(n_modules)
        for key in expected:
            if key not in files:
                raise RunFormatError(f"{path}: missing key '{key}' (n_modules={n_modules})")
        extra = sorted(files - set(expected))
        if extra:
            raise RunFormatError(f"{path}: unexpected key '{extra[0]}' (n_modules={n_modules})")
        modules = [
            ModuleStreams(**{s: archive[module_key(i, s)] for s in MODULE_STREAMS})
            for i in range(n_modules)
        ]
        record = RunRecord(archive[CAMERA_T_KEY], archive[CAMERA_YAW_KEY], modules, meta)
    return validate_record(record, str(path))


def rig_settings(meta: Mapping[str, Any]) -> dict[str, Any] | None:
    """The rig that made a simulated run, from its metadata: the scene file and its physics,
    the operator, camera and grasp (not the objects, run counts or seeds); None for a
    recording or a run without them."""
    config, scene = meta.get("config"), meta.get("scene")
    if not isinstance(config, Mapping) or not isinstance(scene, Mapping):
        return None
    return json.loads(json.dumps({
        "scene_file": config.get("scene"), "scene": scene, "operator": config.get("operator"),
        "camera": config.get("camera"), "grasp": config.get("grasp")}))


def list_runs(dataset_dir: str | os.PathLike[str]) -> list[Path]:
    """The ``*.npz`` run files directly in ``dataset_dir``, sorted by file name."""
    dataset_dir = Path(dataset_dir)
    if not dataset_dir.is_dir():
        raise FileNotFoundError(f"dataset directory {dataset_dir} does not exist")
    runs = sorted(p for p in dataset_dir.glob("*.npz") if p.is_file())
    if not runs:
        raise ValueError(f"dataset directory {dataset_dir} holds no *.npz run files")
    return runs
