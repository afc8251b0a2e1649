"""Run file format: round trip, validation errors, atomic writes."""

import json

import numpy as np
import pytest

from drake_tacto.learning.pose import dataset
from drake_tacto.learning.pose.dataset import (
    FORMAT_VERSION,
    RunFormatError,
    RunRecord,
    read_run,
    run_keys,
    write_run,
)
from drake_tacto.learning.pose.synthetic import synthetic_run


@pytest.fixture
def record():
    return synthetic_run(3, n_modules=2, duration_s=1.0)


def _arrays(path):
    with np.load(path, allow_pickle=False) as archive:
        return {k: archive[k] for k in archive.files}


def _rewrite(path, **changes):
    """Re-save a valid run file with some arrays replaced (None deletes the key)."""
    arrays = _arrays(path)
    for key, value in changes.items():
        key = key.replace("__", "/")
        if value is None:
            del arrays[key]
        else:
            arrays[key] = value
    np.savez(path, **arrays)


def test_round_trip(tmp_path, record):
    path = write_run(tmp_path / "run.npz", record)
    back = read_run(path)
    np.testing.assert_array_equal(back.camera_t_s, record.camera_t_s)
    np.testing.assert_array_equal(back.camera_yaw_rad, record.camera_yaw_rad)
    for a, b in zip(back.modules, record.modules, strict=True):
        for stream in dataset.MODULE_STREAMS:
            np.testing.assert_array_equal(getattr(a, stream), getattr(b, stream))
    assert back.meta["object"] == record.meta["object"]
    assert back.meta["n_modules"] == 2
    assert back.meta["format_version"] == FORMAT_VERSION


def test_file_is_plain_npz_without_pickle(tmp_path, record):
    path = write_run(tmp_path / "run.npz", record)
    arrays = _arrays(path)
    assert list(arrays) == run_keys(2)
    assert arrays["m1/marg/acc_m_s2"].shape[1] == 3
    assert json.loads(str(arrays["meta_json"][()]))["source"] == "sim"


def test_missing_stream(tmp_path, record):
    path = write_run(tmp_path / "run.npz", record)
    _rewrite(path, m1__marg__gyro_rad_s=None)
    with pytest.raises(ValueError, match=r"run\.npz: missing key 'm1/marg/gyro_rad_s'"):
        read_run(path)


def test_timestamps_backwards(tmp_path, record):
    path = write_run(tmp_path / "run.npz", record)
    t = record.modules[0].baro_t_s.copy()
    t[5], t[6] = t[6], t[5]
    _rewrite(path, m0__baro__t_s=t)
    with pytest.raises(
        RunFormatError, match=r"run\.npz: key 'm0/baro/t_s' is not strictly increasing at index 6"
    ):
        read_run(path)


def test_repeated_timestamp_is_not_increasing(tmp_path, record):
    path = write_run(tmp_path / "run.npz", record)
    t = record.camera_t_s.copy()
    t[3] = t[2]
    _rewrite(path, camera__t_s=t)
    with pytest.raises(RunFormatError, match="'camera/t_s' is not strictly increasing at index 3"):
        read_run(path)


def test_nan_sample(tmp_path, record):
    path = write_run(tmp_path / "run.npz", record)
    acc = record.modules[1].acc_m_s2.copy()
    acc[7, 2] = np.nan
    _rewrite(path, m1__marg__acc_m_s2=acc)
    with pytest.raises(
        RunFormatError, match=r"run\.npz: key 'm1/marg/acc_m_s2' holds a NaN at sample 7"
    ):
        read_run(path)


def test_inconsistent_lengths(tmp_path, record):
    path = write_run(tmp_path / "run.npz", record)
    _rewrite(path, m0__baro__counts=record.modules[0].baro_counts[:-1])
    with pytest.raises(RunFormatError, match="'m0/baro/counts' has .* samples but 'm0/baro/t_s'"):
        read_run(path)


def test_meta_must_match_modules(tmp_path, record):
    path = write_run(tmp_path / "run.npz", record)
    meta = {**record.meta, "n_modules": 2, "source": "lab"}
    _rewrite(path, meta_json=np.array(json.dumps(meta)))
    with pytest.raises(RunFormatError, match="source='lab'"):
        read_run(path)
    _rewrite(path, meta_json=np.array(json.dumps({**meta, "source": "real", "n_modules": 1})))
    with pytest.raises(RunFormatError, match="unexpected key 'm1/baro/counts'"):
        read_run(path)


def test_invalid_record_is_not_written(tmp_path, record):
    record.modules[0].mag_gauss[0, 0] = np.inf
    with pytest.raises(
        RunFormatError, match="'m0/marg/mag_gauss' holds an infinite value at sample 0"
    ):
        write_run(tmp_path / "run.npz", record)
    assert list(tmp_path.iterdir()) == []


def test_failed_write_keeps_existing_file(tmp_path, record, monkeypatch):
    path = write_run(tmp_path / "run.npz", record)
    before = path.read_bytes()

    def broken_savez(f, **arrays):
        f.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", broken_savez)
    with pytest.raises(OSError, match="disk full"):
        write_run(path, synthetic_run(4, n_modules=2, duration_s=1.0))
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["run.npz"]


def test_truncated_run_file_is_named(tmp_path, record):
    path = write_run(tmp_path / "run.npz", record)
    path.write_bytes(path.read_bytes()[:300])
    with pytest.raises(RunFormatError, match=r"run\.npz: not a readable npz run file"):
        read_run(path)
    with pytest.raises(RunFormatError, match=r"nowhere\.npz: run file not found"):
        read_run(tmp_path / "nowhere.npz")


def test_a_single_array_named_npz_and_non_json_meta_are_named(tmp_path, record):
    fake = tmp_path / "array.npz"
    with fake.open("wb") as f:
        np.save(f, np.zeros(3))
    with pytest.raises(RunFormatError, match=r"array\.npz: .*not an npz archive"):
        read_run(fake)
    bad = RunRecord(record.camera_t_s, record.camera_yaw_rad, record.modules,
                    {**record.meta, "seed": np.int64(3)})
    with pytest.raises(RunFormatError, match=r"run\.npz: key 'meta_json': meta must be plain JSON"):
        write_run(tmp_path / "run.npz", bad)
    assert not (tmp_path / "run.npz").exists()
