"""Which sensor channels carry a linear reading of the yaw, and how much a static nonlinear map adds.

On the rolling folds of ``pose evaluate`` (window 40, channels standardised with the training
fold's statistics), for each channel group (all, barometers, accelerometers, gyroscopes,
magnetometers) ridge regression on the flattened window and on the window's last row alone,
its penalty chosen per fold as the one with the best validation R² (so an upper bound on
what the evaluation's ``ridge_tuned`` reaches); then gradient-boosted trees on the last row,
and on the last row with the window's mean and standard deviation: a nonlinear map without
the history's order. Printed: R² per fold and the mean.

Usage::

    python scripts/pose_channel_probe.py runs/pose/full20
"""

import argparse
import warnings
from pathlib import Path

import numpy as np
from scipy.linalg import LinAlgWarning
from sklearn.ensemble import HistGradientBoostingRegressor
from sklearn.linear_model import Ridge
from sklearn.metrics import r2_score

from drake_tacto.learning.pose.evaluate import EvalConfig, load_runs, rolling_folds, windows_for

GROUPS = {"all": "", "barometers": "counts", "accelerometers": "acc", "gyroscopes": "gyro",
          "magnetometers": "mag"}
ALPHAS = 10.0 ** np.arange(-2, 5)


def best_ridge(x_tr: np.ndarray, y_tr: np.ndarray, x_va: np.ndarray, y_va: np.ndarray) -> float:
    """The best validation R² over the penalties :data:`ALPHAS`."""
    return max(r2_score(y_va, Ridge(alpha=a).fit(x_tr, y_tr).predict(x_va)) for a in ALPHAS)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dataset", type=Path)
    p.add_argument("--window", type=int, default=40)
    p.add_argument("--folds", type=int, default=4)
    args = p.parse_args()
    # The least-penalised fits of the flattened windows are ill-conditioned; they lose anyway.
    warnings.filterwarnings("ignore", category=LinAlgWarning)
    config = EvalConfig()
    windows = windows_for(load_runs(args.dataset, config), args.window, config)
    names = windows.feature_names
    scores: dict[str, list[float]] = {}
    for fold in rolling_folds(windows, args.folds):
        train, val = windows.select(fold.train), windows.select(fold.val)
        x_tr, x_va = train.gather(), val.gather()  # (N, window, F)
        flat = x_tr.reshape(-1, x_tr.shape[2])
        mean, std = flat.mean(0), flat.std(0) + 1e-9
        x_tr, x_va = (x_tr - mean) / std, (x_va - mean) / std
        for group, key in GROUPS.items():
            cols = np.array([i for i, n in enumerate(names) if key in n], dtype=int)
            a, b = x_tr[:, :, cols], x_va[:, :, cols]
            scores.setdefault(f"ridge, window, {group}", []).append(best_ridge(
                a.reshape(len(a), -1), train.y, b.reshape(len(b), -1), val.y))
            scores.setdefault(f"ridge, last row, {group}", []).append(
                best_ridge(a[:, -1], train.y, b[:, -1], val.y))

        def stats(x: np.ndarray) -> np.ndarray:
            return np.concatenate([x[:, -1], x.mean(1), x.std(1)], axis=1)

        for label, f in (("trees, last row", lambda x: x[:, -1]),
                         ("trees, last row + window mean and std", stats)):
            trees = HistGradientBoostingRegressor(max_iter=300, random_state=0)
            scores.setdefault(label, []).append(
                r2_score(val.y, trees.fit(f(x_tr), train.y).predict(f(x_va))))
        print(f"fold {fold.index} done", flush=True)
    for label, values in scores.items():
        print(f"{label:45s} R² mean {np.mean(values):.3f}  by fold "
              + " ".join(f"{v:.3f}" for v in values))


if __name__ == "__main__":
    main()
