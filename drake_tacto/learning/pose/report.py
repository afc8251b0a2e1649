"""Tables (markdown + CSV) and plots of the cross-validation, laid out like the thesis'.

Plots use matplotlib's object API (``matplotlib.figure.Figure``, rendered by Agg), so no
pyplot state or display backend is involved.
"""

from __future__ import annotations

import csv
import io
import json
from collections import defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib import colormaps
from matplotlib.figure import Figure
from sklearn.metrics import mean_absolute_error

from drake_tacto.io import atomic_write, write_atomically
from drake_tacto.learning.pose.align import AlignedRun
from drake_tacto.learning.pose.windows import WindowSet

if TYPE_CHECKING:
    from drake_tacto.learning.pose.evaluate import FitResult

METRIC_LABELS = {"mae": "MAE [rad]", "mse": "MSE [rad²]", "r2": "R²", "ev": "EXP"}
HIGHER_IS_BETTER = {"mae": False, "mse": False, "r2": True, "ev": True}
MODEL_NAMES = {
    "lstm": "LSTM",
    "gru": "GRU (compact)",
    "lstm_distilled": "LSTM (compact), distilled",
    "gru_distilled": "GRU (compact), distilled",
    "ridge": "Ridge regressor",
    "ridge_tuned": "Ridge regressor, α tuned per fold",
    "linear": "Linear regressor",
}
"""Display name of each model name of the cross-validation (a kind, or ``{kind}_distilled``
for a compact model trained on the teacher's labels), in table order."""


def write_json(path: Path, data: dict[str, Any]) -> Path:
    """Write ``data`` as indented JSON; returns ``path``."""
    return write_atomically(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


def _write_csv(path: Path, rows: Sequence[dict[str, Any]]) -> Path:
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=list(rows[0]) if rows else [])
    writer.writeheader()
    writer.writerows(rows)
    return write_atomically(path, text.getvalue())


def summarize(fits: Iterable[FitResult]) -> list[dict[str, Any]]:
    """Mean and population std of every metric per (model, window), in model then window order."""
    groups: dict[tuple[str, int], list[FitResult]] = defaultdict(list)
    for fit in fits:
        groups[(fit.kind, fit.window)].append(fit)
    rows = []
    for (kind, window), group in sorted(
        groups.items(), key=lambda kv: (list(MODEL_NAMES).index(kv[0][0]), kv[0][1])
    ):
        row: dict[str, Any] = {"model": kind, "window": window, "n_fits": len(group)}
        for metric in METRIC_LABELS:
            values = np.array([f.metrics[metric] for f in group])
            row[f"{metric}_mean"], row[f"{metric}_std"] = float(values.mean()), float(values.std())
        row["best_epoch_mean"] = float(np.mean([f.history.best_epoch for f in group]))
        rows.append(row)
    return rows


def run_objects(runs: Sequence[AlignedRun]) -> list[str]:
    """Each run's object name from its metadata (``object.name``), else the run's name."""
    return [str((run.meta.get("object") or {}).get("name") or run.name) for run in runs]


def summarize_by_object(
    fits: Iterable[FitResult], windows: WindowSet, objects: Sequence[str]
) -> list[dict[str, Any]]:
    """Validation error per (model, object): each fit's MAE [rad] and mean error (bias,
    prediction − label) over its validation windows of that object, then their mean and
    population std over the fits. ``objects`` names the object of each run of ``windows``."""
    if len(objects) != len(windows.run_names):
        raise ValueError(f"{len(objects)} object names for {len(windows.run_names)} runs")
    run_object = np.asarray(objects, dtype=object)
    groups: dict[tuple[str, str], list[tuple[float, float]]] = defaultdict(list)
    for fit in fits:
        if fit.window != windows.window:
            raise ValueError(f"a window-{fit.window} fit against window-{windows.window} windows")
        y, obj = windows.y[fit.val_index], run_object[windows.run_id[fit.val_index]]
        for name in dict.fromkeys(obj):
            m = obj == name
            groups[fit.kind, name].append(
                (float(mean_absolute_error(y[m], fit.y_pred[m])), float(np.mean(fit.y_pred[m] - y[m])))
            )
    order = list(dict.fromkeys(objects))
    rows = []
    for (kind, name), values in sorted(
        groups.items(), key=lambda kv: (list(MODEL_NAMES).index(kv[0][0]), order.index(kv[0][1]))
    ):
        mae, bias = np.array(values).T
        rows.append({"model": kind, "object": name, "n_fits": len(values),
                     "mae_mean": float(mae.mean()), "mae_std": float(mae.std()),
                     "bias_mean": float(bias.mean()), "bias_std": float(bias.std())})
    return rows


def write_object_tables(stem: Path, rows: Sequence[dict[str, Any]], window: int) -> list[Path]:
    """``stem.md`` (a model per row, an object per column) and ``stem.csv``."""
    objects = list(dict.fromkeys(r["object"] for r in rows))
    cells = {(r["model"], r["object"]): r for r in rows}
    body = []
    for kind in dict.fromkeys(r["model"] for r in rows):
        body.append([MODEL_NAMES[kind]] + [
            f"{c['mae_mean']:.4f} ± {c['mae_std']:.4f} ({c['bias_mean']:+.4f})"
            if (c := cells.get((kind, o))) else "" for o in objects])
    md = stem.with_suffix(".md")
    write_atomically(
        md,
        f"# Validation error by object, window {window}\n\nMAE [rad], mean ± std over the "
        "fits whose validation block holds the object; in brackets the mean error "
        "(prediction − label, rad).\n\n" + _markdown_table(["Model", *objects], body) + "\n"
    )
    return [md, _write_csv(stem.with_suffix(".csv"), rows)]


def _cell(row: dict[str, Any], metric: str) -> str:
    return f"{row[f'{metric}_mean']:.4f} ± {row[f'{metric}_std']:.4f}"


def _markdown_table(header: Sequence[str], body: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(":---:" for _ in header) + "|"]
    return "\n".join(lines + ["| " + " | ".join(cells) + " |" for cells in body])


def write_window_tables(
    stem: Path, rows: Sequence[dict[str, Any]], architectures: dict[str, str]
) -> list[Path]:
    """``stem.md`` (one thesis-style table per model, best MAE in bold) and ``stem.csv``."""
    parts = ["# Window-size sweep", ""]
    for kind in dict.fromkeys(r["model"] for r in rows):
        mine = [r for r in rows if r["model"] == kind]
        best = min(mine, key=lambda r: r["mae_mean"])
        body = []
        for r in mine:
            cells = [str(r["window"])] + [_cell(r, m) for m in METRIC_LABELS]
            body.append([f"**{c}**" for c in cells] if r is best else cells)
        parts += [
            f"## {MODEL_NAMES[kind]}: {architectures[kind]}",
            "",
            f"Mean ± std over {mine[0]['n_fits']} fits (folds × iterations); MAE in rad, "
            "MSE in rad². Best MAE in bold.",
            "",
            _markdown_table(["Window", "MAE", "MSE", "R²", "EXP"], body),
            "",
        ]
    md = stem.with_suffix(".md")
    write_atomically(md, "\n".join(parts))
    return [md, _write_csv(stem.with_suffix(".csv"), rows)]


def write_comparison_tables(stem: Path, rows: Sequence[dict[str, Any]], window: int) -> list[Path]:
    """``stem.md`` and ``stem.csv``: the models at one window, with their cost figures."""
    body = [
        [MODEL_NAMES[r["model"]], r["architecture"]]
        + [_cell(r, m) for m in METRIC_LABELS]
        + [f"{r['n_params']:,}", f"{r['flops']:,}", f"{r['latency_ms']:.3f}"]
        for r in rows
    ]
    header = [
        "Model",
        "Architecture",
        "MAE",
        "MSE",
        "R²",
        "EXP",
        "Parameters",
        "FLOPs / prediction",
        "CPU latency [ms]",
    ]
    md = stem.with_suffix(".md")
    write_atomically(
        md,
        f"# Model comparison, window {window}\n\nMean ± std over folds × iterations; MAE in "
        "rad, MSE in rad². Latency: median single-window prediction on one CPU thread.\n\n"
        + _markdown_table(header, body)
        + "\n"
    )
    return [md, _write_csv(stem.with_suffix(".csv"), rows)]


def write_alignment_csv(path: Path, runs: Sequence[AlignedRun]) -> Path:
    """One row per run with its :class:`~drake_tacto.learning.pose.align.AlignmentReport`."""
    rows = []
    for run in runs:
        assert run.report is not None
        r = run.report
        rows.append(
            {
                "run": r.run, "n_rows": r.n_rows, "n_frames": r.n_frames,
                "n_frames_dropped": r.n_frames_dropped, "mean_label_offset_ms": 1e3 * r.mean_label_offset_s,
                "max_label_offset_ms": 1e3 * r.max_label_offset_s,
                "mean_row_offset_ms": 1e3 * r.mean_row_offset_s, "mean_rows_per_frame": r.mean_rows_per_frame,
            }
        )  # fmt: skip
    return _write_csv(path, rows)


def write_fits_csv(path: Path, fits: Sequence[FitResult]) -> Path:
    """One row per trained model: scores, sizes, best epoch and training time."""
    rows = [
        {
            "model": f.kind, "window": f.window, "fold": f.fold, "iteration": f.iteration,
            "seed": f.seed, **f.metrics, "n_train": f.n_train, "n_val": f.n_val,
            "n_purged": f.n_purged, "best_epoch": f.history.best_epoch,
            "ridge_alpha": f.ridge_alpha, "seconds": f.history.seconds,
        }
        for f in fits
    ]  # fmt: skip
    return _write_csv(path, rows)


def write_history_csv(path: Path, fits: Sequence[FitResult]) -> Path:
    """Per-epoch training and validation MAE [rad] of every fit."""
    rows = [
        {"model": f.kind, "window": f.window, "fold": f.fold, "iteration": f.iteration,
         "epoch": e, "train_mae": tr, "val_mae": va}
        for f in fits
        for e, (tr, va) in enumerate(zip(f.history.train_loss, f.history.val_loss, strict=False))
    ]  # fmt: skip
    return _write_csv(path, rows)


def write_predictions_csv(path: Path, windows: WindowSet, y_pred: np.ndarray) -> Path:
    """One row per label: run, label time [s], true and predicted yaw [rad]."""
    rows = [
        {"run": windows.run_names[k], "t_s": t, "yaw_true_rad": y, "yaw_pred_rad": p}
        for k, t, y, p in zip(windows.run_id, windows.label_t_s, windows.y, y_pred, strict=True)
    ]
    return _write_csv(path, rows)


def plot_metrics_vs_window(path: Path, rows: Sequence[dict[str, Any]]) -> Path:
    """Four panels (MAE, MSE, R², EXP) of mean ± std against window size, best marked."""
    fig = Figure(figsize=(10, 7), layout="constrained")
    axes = fig.subplots(2, 2).ravel()
    for ax, (metric, label) in zip(axes, METRIC_LABELS.items(), strict=True):
        for kind in dict.fromkeys(r["model"] for r in rows):
            mine = [r for r in rows if r["model"] == kind]
            w = np.array([r["window"] for r in mine])
            mean = np.array([r[f"{metric}_mean"] for r in mine])
            std = np.array([r[f"{metric}_std"] for r in mine])
            line = ax.errorbar(w, mean, yerr=std, marker="o", capsize=3, label=MODEL_NAMES[kind])
            best = int(np.argmax(mean) if HIGHER_IS_BETTER[metric] else np.argmin(mean))
            ax.plot(w[best], mean[best], "*", ms=14, color=line[0].get_color())
        ax.set(xlabel="window [samples]", ylabel=label)
        ax.grid(alpha=0.3)
    if rows:
        axes[0].legend()
    else:
        axes[0].set_title("no window sweep in this configuration")
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=120))
    return path


def plot_loss_curves(path: Path, fits: Sequence[FitResult]) -> Path:
    """Mean ± std training and validation MAE per epoch for each window; the dashed line is
    the mean best epoch."""
    fig = Figure(figsize=(11, 4.5), layout="constrained")
    ax_train, ax_val = fig.subplots(1, 2, sharey=True)
    by_window: dict[int, list[FitResult]] = defaultdict(list)
    for f in fits:
        if len(f.history.val_loss) > 1:
            by_window[f.window].append(f)
    colors = iter(_colormap(len(by_window)))
    for window, group in sorted(by_window.items()):
        color = next(colors)
        n = min(len(f.history.val_loss) for f in group)
        for ax, key in ((ax_train, "train_loss"), (ax_val, "val_loss")):
            curves = np.array([getattr(f.history, key)[:n] for f in group])
            mean, std = curves.mean(axis=0), curves.std(axis=0)
            ax.plot(np.arange(n), mean, color=color, label=f"w={window}")
            ax.fill_between(np.arange(n), mean - std, mean + std, color=color, alpha=0.15)
        ax_val.axvline(np.mean([f.history.best_epoch for f in group]), color=color, ls="--", lw=0.8)
    ax_train.set(title="training", xlabel="epoch", ylabel="MAE [rad]")
    ax_val.set(title="validation", xlabel="epoch")
    if by_window:
        ax_val.legend(fontsize="small", ncol=2)
    else:
        ax_val.text(0.5, 0.5, "no multi-epoch fits", ha="center", transform=ax_val.transAxes)
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=120))
    return path


def _colormap(n: int) -> list[Any]:
    return [colormaps["viridis"](x) for x in np.linspace(0, 0.9, max(n, 1))]


def plot_prediction_trace(
    path: Path, windows: WindowSet, predictions: dict[str, np.ndarray]
) -> Path:
    """True and predicted yaw [rad] against time, one panel per model: each run's label
    times [s], the runs laid one after another in their order; dotted lines mark run
    boundaries."""
    fig = Figure(figsize=(12, 2.6 * max(len(predictions), 1) + 0.6), layout="constrained")
    axes = np.atleast_1d(
        fig.subplots(max(len(predictions), 1), 1, sharex=True, squeeze=False)[:, 0]
    )
    x = recording_time_s(windows)
    starts = np.flatnonzero(np.diff(windows.run_id)) + 1
    boundaries = (x[starts - 1] + x[starts]) / 2
    for ax, (name, y_pred) in zip(axes, predictions.items(), strict=False):
        ax.plot(x, windows.y, color="black", lw=1.0, label="camera (truth)")
        ax.plot(x, y_pred, lw=0.9, alpha=0.85, label=MODEL_NAMES.get(name, name))
        for b in boundaries:
            ax.axvline(b, color="gray", lw=0.5, ls=":")
        ax.set(ylabel="yaw [rad]")
        ax.legend(loc="upper right", fontsize="small")
    axes[-1].set(xlabel="time [s] (runs one after another)")
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=120))
    return path


def recording_time_s(windows: WindowSet, gap_s: float = 1.0) -> np.ndarray:
    """Label times [s] with the runs laid end to end in the windows' order, ``gap_s`` apart
    (each run's own clock restarts; NaN label times, of unlabelled windows, stay NaN)."""
    t = np.asarray(windows.label_t_s, dtype=float).copy()
    offset, end = 0.0, None
    starts = np.r_[0, np.flatnonzero(np.diff(windows.run_id)) + 1, len(t)]
    for a, b in zip(starts[:-1], starts[1:], strict=True):
        seg = t[a:b]
        if end is not None and np.isfinite(seg).any():
            offset = end + gap_s - np.nanmin(seg)
        t[a:b] = seg + offset
        if np.isfinite(t[a:b]).any():
            end = float(np.nanmax(t[a:b]))
    return t


def plot_predictions(path: Path, windows: WindowSet, fits: Sequence[FitResult]) -> Path:
    """Predicted vs true yaw on the validation block of the given fits (iteration 0 each)."""
    fits = [f for f in fits if f.iteration == 0]
    if not fits:
        return plot_prediction_trace(path, windows.select(np.zeros(0, dtype=np.int64)), {})
    return plot_prediction_trace(
        path, windows.select(fits[0].val_index), {f.kind: f.y_pred for f in fits}
    )
