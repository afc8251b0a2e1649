"""Train the thesis' LSTM (512/256 + 128/64/32) on one rolling fold of a yaw dataset.

An indicative CPU figure where the full protocol (4 folds x 6 iterations x 400 epochs) is GPU
work. Usage::

    OMP_NUM_THREADS=1 python scripts/pose_thesis_lstm_fold.py runs/pose/full \\
        --fold 3 --window 40 --epochs 12 --lr 1e-3 --out runs/pose/thesis_lstm_fold3.json
"""

import argparse
import json
import time
from pathlib import Path

import torch

from drake_tacto.io import write_atomically
from drake_tacto.learning.pose.evaluate import (
    EvalConfig,
    load_runs,
    regression_metrics,
    rolling_folds,
    windows_for,
)
from drake_tacto.learning.pose.models import TrainConfig, fit_model


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dataset", type=Path)
    p.add_argument("--fold", type=int, default=3, help="rolling fold index (0..3)")
    p.add_argument("--window", type=int, default=40)
    p.add_argument("--epochs", type=int, default=12)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    config = EvalConfig(train=TrainConfig(epochs=args.epochs, learning_rate=args.lr))
    windows = windows_for(load_runs(args.dataset, config), args.window, config)
    fold = rolling_folds(windows, config.n_splits)[args.fold]
    train, val = windows.select(fold.train), windows.select(fold.val)
    spec = config.spec("lstm", windows.n_features, args.window)
    start = time.perf_counter()
    model, history = fit_model(spec, train, val, config=config.train, device="cpu", seed=0,
                               progress=True)
    metrics = regression_metrics(val.y, model.predict(val.gather()))
    result = {"dataset": str(args.dataset), "fold": args.fold, "window": args.window,
              "epochs": args.epochs, "learning_rate": args.lr, "n_params": model.n_params,
              "n_train": len(fold.train), "n_val": len(fold.val), "metrics": metrics,
              "best_epoch": history.best_epoch, "train_loss": history.train_loss,
              "val_loss": history.val_loss, "wall_s": time.perf_counter() - start}
    write_atomically(args.out, json.dumps(result, indent=1) + "\n")
    print(json.dumps(metrics))


if __name__ == "__main__":
    main()
