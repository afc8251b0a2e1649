"""Windows: run boundaries, dropped labels, too-long windows, train-fold standardizer."""

import numpy as np
import pytest

from drake_tacto.learning.pose.align import AlignedRun
from drake_tacto.learning.pose.windows import Standardizer, make_windows


def _run(name, run_id, n_rows, label_rows):
    """An aligned run of one module whose column 0 encodes (run, row) as 1000 run + row."""
    rows = np.arange(n_rows)
    samples = np.zeros((n_rows, 10))
    samples[:, 0] = 1000 * run_id + rows
    samples[:, 1] = np.sin(rows)
    label_rows = np.asarray(label_rows)
    return AlignedRun(
        name=name,
        t_s=rows * 0.0025,
        samples=samples,
        label_t_s=label_rows * 0.0025,
        label_yaw_rad=np.pi / 2 + 0.01 * label_rows,
        label_row=label_rows,
        frame_index=np.arange(len(label_rows)),
        frame_of_row=np.zeros(n_rows, dtype=int),
    )


@pytest.fixture
def runs():
    return [
        _run("a", 1, 100, np.arange(0, 100, 8)),  # labels at rows 0, 8, ..., 96
        _run("b", 2, 60, np.arange(3, 60, 8)),  # labels at rows 3, 11, ..., 59
    ]


def test_window_rows_end_at_the_label(runs):
    ws = make_windows(runs, 10)
    windows = ws.gather()
    assert windows.shape == (len(ws), 10, 10)
    assert windows.dtype == np.float32
    codes = windows[:, :, 0].astype(int)
    np.testing.assert_array_equal(np.diff(codes, axis=1), 1)  # consecutive rows, oldest first
    for i in range(len(ws)):
        run = runs[ws.run_id[i]]
        assert (
            codes[i, -1] == 1000 * (ws.run_id[i] + 1) + ws.end_row[i] - ws.run_start[ws.run_id[i]]
        )
        assert ws.y[i] == pytest.approx(np.pi / 2 + 0.01 * (codes[i, -1] % 1000))
        assert ws.label_t_s[i] in run.label_t_s
    np.testing.assert_array_equal(ws.flat()[:, :10], windows[:, 0, :])


def test_no_window_crosses_a_run_boundary(runs):
    for window in (1, 5, 12, 40, 60):
        ws = make_windows(runs, window)
        first = ws.run_start[ws.run_id]
        last = ws.run_start[ws.run_id + 1] - 1
        assert (ws.start_row >= first).all() and (ws.end_row <= last).all()
        codes = ws.gather()[:, :, 0] // 1000
        assert (codes == codes[:, :1]).all()


def test_labels_without_history_are_dropped_and_counted(runs):
    ws = make_windows(runs, 12)  # needs label row >= 11
    assert ws.n_dropped == {"a": 2, "b": 1}  # a: rows 0, 8; b: row 3
    assert len(ws) == (13 - 2) + (8 - 1)
    ws = make_windows(runs, 60)  # whole of run b, which has a label at row 59
    assert ws.n_dropped == {"a": 8, "b": 7}
    assert len(ws) == 5 + 1
    assert make_windows(runs, 1).n_dropped == {"a": 0, "b": 0}


def test_window_longer_than_a_run_is_an_error(runs):
    with pytest.raises(ValueError, match="window of 61 rows is longer than run b"):
        make_windows(runs, 61)
    with pytest.raises(ValueError, match="positive"):
        make_windows(runs, 0)


def test_covered_rows(runs):
    ws = make_windows(runs, 5)
    idx = np.array([2, 3])
    expected = np.unique(np.concatenate([np.arange(e - 4, e + 1) for e in ws.end_row[idx]]))
    np.testing.assert_array_equal(ws.covered_rows(idx), expected)


def test_standardizer_uses_training_rows_only(runs):
    ws = make_windows(runs, 5)
    train = ws.select(np.arange(6))
    scaler = Standardizer.fit_windows(train)
    rows = train.samples[train.covered_rows()].astype(np.float64)
    np.testing.assert_allclose(scaler.mean, rows.mean(axis=0))
    std = scaler.transform(rows)
    np.testing.assert_allclose(std[:, :2].mean(axis=0), 0, atol=1e-5)
    np.testing.assert_allclose(std[:, :2].std(axis=0), 1, atol=1e-5)
    assert (scaler.std[2:] == 1).all()  # constant channels are only centred
    # Changing rows that no training window reads leaves the standardizer unchanged.
    samples = ws.samples.copy()
    samples[train.covered_rows().max() + 1 :] *= 100
    again = Standardizer.fit_windows(train.with_samples(samples))
    np.testing.assert_array_equal(again.mean, scaler.mean)
    applied = scaler.apply(ws)
    np.testing.assert_allclose(applied.gather(), scaler.transform(ws.gather()), rtol=1e-6)
