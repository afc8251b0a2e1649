"""How much of the yaw label the modules' instantaneous state carries, within and across runs.

For every label of a pose dataset, the mean of the last 8 aligned sample rows (about one
camera frame of barometer and MARG readings, no history) is the feature vector. Printed:

- within each run: the in-sample R² of ridge regression (is the state a function of the yaw
  inside one run?);
- across runs: ridge and gradient-boosted trees on rolling folds of whole runs
  (sklearn's TimeSeriesSplit, as ``pose evaluate`` splits its windows: train on the earlier
  runs, score on the next block). If the first is near 1
  and the second far below, the mapping from yaw to sensor state drifts between runs and
  no window model can do much better than the second.

Usage::

    python scripts/pose_state_probe.py runs/pose/full6
"""

import argparse
from pathlib import Path

import numpy as np
from sklearn.ensemble import HistGradientBoostingRegressor
from sklearn.linear_model import Ridge
from sklearn.metrics import mean_absolute_error, r2_score
from sklearn.model_selection import TimeSeriesSplit
from sklearn.preprocessing import StandardScaler

from drake_tacto.learning.pose.align import align_run
from drake_tacto.learning.pose.dataset import list_runs, read_run

ROWS = 8  # about the thesis' 8 sensor samples per camera frame


def frame_states(dataset: Path) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(run name, (L, F) mean of the last ``ROWS`` rows at each label, (L,) yaw [rad])."""
    out = []
    for path in list_runs(dataset):
        run = align_run(read_run(path), path.stem)
        k = run.label_row
        csum = np.cumsum(np.vstack([np.zeros(run.samples.shape[1]), run.samples]), axis=0)
        lo = np.maximum(k - ROWS + 1, 0)
        out.append((run.name, (csum[k + 1] - csum[lo]) / (k + 1 - lo)[:, None],
                    run.label_yaw_rad))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dataset", type=Path)
    p.add_argument("--folds", type=int, default=4)
    args = p.parse_args()
    runs = frame_states(args.dataset)
    within = []
    for _, x, y in runs:
        x = StandardScaler().fit_transform(x)
        within.append(r2_score(y, Ridge(alpha=1.0).fit(x, y).predict(x)))
    print(f"{len(runs)} runs; within-run ridge R² (in-sample): mean {np.mean(within):.3f}, "
          f"min {np.min(within):.3f}")
    splits = TimeSeriesSplit(n_splits=args.folds).split(np.arange(len(runs)))
    for fold, (train_idx, test_idx) in enumerate(splits):
        train, test = [runs[i] for i in train_idx], [runs[i] for i in test_idx]
        x_tr, y_tr = np.vstack([r[1] for r in train]), np.hstack([r[2] for r in train])
        x_te, y_te = np.vstack([r[1] for r in test]), np.hstack([r[2] for r in test])
        scaler = StandardScaler().fit(x_tr)
        row = []
        for name, model in (("ridge", Ridge(alpha=1.0)),
                            ("trees", HistGradientBoostingRegressor(random_state=0))):
            pred = model.fit(scaler.transform(x_tr), y_tr).predict(scaler.transform(x_te))
            row.append(f"{name} MAE {mean_absolute_error(y_te, pred):.4f} R² "
                       f"{r2_score(y_te, pred):.3f}")
        print(f"fold {fold} (train {len(train)} runs, test {len(test)}): " + ", ".join(row))


if __name__ == "__main__":
    main()
