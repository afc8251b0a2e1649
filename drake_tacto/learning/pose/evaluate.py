"""Rolling-basis cross-validation, the window sweep, and the train/evaluate entry points.

Protocol (thesis chapter 2): runs are aligned, concatenated in time order (file-name order,
or ``meta_json``'s run index with ``run_order="meta"``) and cut into windows. scikit-learn's
``TimeSeriesSplit(n_splits=4)`` on the concatenated labels gives the folds: fold k trains
on the first k+1 blocks and validates on block k+2. Training windows that share a sample
row with a validation window (the last few before the boundary, in the same run) are
purged, and :func:`assert_no_leakage` checks every fold. The standardizer is fitted on the
training rows of each fold. Each fold is trained ``iterations`` times with seeds
``seed + 1000 * fold + iteration`` (deterministic ridge/linear models are fitted once per
fold). Scores are scikit-learn's MAE [rad], MSE [rad²], R² and explained variance,
reported as mean ± std (population std, ddof=0) over folds x iterations. With
``distill_kind``, a compact model also trains on each fit's :func:`distillation_windows`,
labelled by the teacher LSTM of the same fold and iteration (reported as ``{kind}_distilled``).

Outputs of :func:`run_window_sweep` in ``out_dir``: ``config.json``, ``alignment.csv``,
``cv_results.csv`` (one row per fit), ``loss_history.csv``, ``window_sweep.{md,csv}``,
``model_comparison.{md,csv}``, ``metrics_vs_window.png``, ``loss_curves.png``,
``predictions_w{W}.png``, and ``models/{name}_w{W}.safetensors`` (+ ``.json``): the
last fold's first-iteration model of each compared model. An earlier sweep's outputs in
``out_dir`` are moved to ``out_dir/replaced-<k>/`` before anything is written.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
from collections.abc import Iterable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import sklearn
import torch
from sklearn.metrics import (
    explained_variance_score,
    mean_absolute_error,
    mean_squared_error,
    r2_score,
)
from sklearn.model_selection import TimeSeriesSplit
from tqdm.auto import tqdm

from drake_tacto.io import read_json_mapping, set_aside
from drake_tacto.learning.pose import report
from drake_tacto.learning.pose.align import AlignedRun, AlignmentConfig, align_files
from drake_tacto.learning.pose.dataset import list_runs, rig_settings
from drake_tacto.learning.pose.models import (
    LINEAR_KINDS,
    RECURRENT_KINDS,
    ModelSpec,
    TrainConfig,
    TrainHistory,
    YawModel,
    describe,
    fit_model,
    load_model,
    model_cost,
    resolve_device,
    save_model,
    sidecar_path,
    stored_alignment,
    window_mae,
)
from drake_tacto.learning.pose.windows import WindowSet, make_windows


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation protocol; the defaults are the thesis' (the ``full`` profile).

    Attributes:
        windows: window sizes [rows] of the sweep (thesis 5..60 step 5).
        n_splits: TimeSeriesSplit folds (thesis 4).
        iterations: trainings per fold with different seeds (thesis 6).
        sweep_models: model kinds swept over ``windows`` (thesis: the LSTM).
        compare_models: kinds compared at ``compare_window`` (regression comparison table).
        compare_window: window [rows] of the comparison table (thesis best: 40).
        train: optimiser settings (thesis: 400 epochs, batch 128, lr 0.00025).
        lstm_recurrent, lstm_dense: thesis LSTM sizes (512, 256) and (128, 64, 32).
        gru_recurrent, gru_dense: compact GRU sizes (64,) and (32,).
        ridge_alpha: ridge L2 penalty on standardised inputs (scikit-learn's default 1).
        ridge_alphas: penalties that ``ridge_tuned`` tries on every fold; it keeps the one
            with the lowest validation MAE, the same selection that the networks get from
            keeping their best epoch (the thesis' ridge row has no such selection).
        label_stride: keep every k-th label (1: all) to subsample for quick runs.
        max_runs: use only the first runs in time order (None: all).
        run_order: ``"name"`` (file name) or ``"meta"`` (meta run_index, object name, file).
        alignment: alignment settings.
        latency_repeats: timeit repeats for the latency column (0: skip timing).
        distill_kind: kind of a compact model trained at ``compare_window`` on the labels
            of the ``teacher``'s model of the same fold and iteration, reported as
            ``{kind}_distilled`` (None: none; the thesis has none). See
            :func:`distillation_windows`.
        distill_recurrent, distill_dense: its sizes.
        teacher: the compared kind whose fold models label its windows.
        distill_stride: rows between the ends of its training windows.
        epoch_selection: ``"validation"`` (the thesis: each network keeps its epoch with
            the lowest loss on the validation block it is then scored on, an optimistic
            score) or ``"inner"`` (the epoch is chosen on the last ``inner_fraction`` of
            the fold's training windows, the network is then trained again on all of them
            for that many epochs, and the validation block is only scored; measured
            1.0–1.2x the training time: the first pass scores a smaller block and the
            refit stops at the chosen epoch).
        inner_fraction: share of the training windows that ``"inner"`` selects on.
    """

    windows: tuple[int, ...] = tuple(range(5, 61, 5))
    n_splits: int = 4
    iterations: int = 6
    sweep_models: tuple[str, ...] = ("lstm",)
    compare_models: tuple[str, ...] = ("lstm", "gru", "ridge", "ridge_tuned", "linear")
    compare_window: int = 40
    train: TrainConfig = field(default_factory=TrainConfig)
    lstm_recurrent: tuple[int, ...] = (512, 256)
    lstm_dense: tuple[int, ...] = (128, 64, 32)
    gru_recurrent: tuple[int, ...] = (64,)
    gru_dense: tuple[int, ...] = (32,)
    ridge_alpha: float = 1.0
    ridge_alphas: tuple[float, ...] = (1.0, 10.0, 100.0, 1000.0, 10000.0)
    label_stride: int = 1
    max_runs: int | None = None
    run_order: str = "name"
    alignment: AlignmentConfig = field(default_factory=AlignmentConfig)
    latency_repeats: int = 5
    distill_kind: str | None = None
    distill_recurrent: tuple[int, ...] = (32, 16)
    distill_dense: tuple[int, ...] = (16, 8, 4)
    teacher: str = "lstm"
    distill_stride: int = 2
    epoch_selection: str = "validation"
    inner_fraction: float = 0.2

    def __post_init__(self) -> None:
        if self.epoch_selection not in ("validation", "inner"):
            raise ValueError(f"epoch_selection must be 'validation' or 'inner', got "
                             f"{self.epoch_selection!r}")
        if not 0 < self.inner_fraction < 1:
            raise ValueError(f"inner_fraction must be in (0, 1), got {self.inner_fraction}")
        if not self.ridge_alphas or min(self.ridge_alphas) <= 0:
            raise ValueError(f"ridge_alphas must be positive penalties, got {self.ridge_alphas}")
        if self.distill_kind is None:
            return
        if self.distill_kind not in RECURRENT_KINDS:
            raise ValueError(
                f"distill_kind must be one of {RECURRENT_KINDS} or None, got {self.distill_kind!r}"
            )
        if self.teacher not in self.compare_models:
            raise ValueError(
                f"teacher {self.teacher!r} is not one of compare_models {self.compare_models}"
            )
        if self.teacher not in RECURRENT_KINDS:  # one teacher per fold and iteration
            raise ValueError(f"teacher must be one of {RECURRENT_KINDS}, got {self.teacher!r}")
        if self.distill_stride < 1:
            raise ValueError(f"distill_stride must be a positive row count, got {self.distill_stride}")

    @property
    def distilled_name(self) -> str | None:
        """Model name of the distilled compact model, ``"{distill_kind}_distilled"``."""
        return None if self.distill_kind is None else f"{self.distill_kind}_distilled"

    @property
    def compared_names(self) -> tuple[str, ...]:
        """The models of the comparison table: ``compare_models`` and the distilled one."""
        return self.compare_models + ((self.distilled_name,) if self.distilled_name else ())

    def spec(self, kind: str, n_features: int, window: int) -> ModelSpec:
        """The architecture of ``kind`` (or of the distilled model's name) under this
        configuration."""
        if kind == self.distilled_name:
            assert self.distill_kind is not None
            return ModelSpec(
                self.distill_kind, n_features, window, self.distill_recurrent, self.distill_dense
            )
        sizes = {
            "lstm": (self.lstm_recurrent, self.lstm_dense),
            "gru": (self.gru_recurrent, self.gru_dense),
        }.get(kind, ((), ()))
        if kind == "ridge_tuned":  # the penalty is chosen per fold (cross_validate)
            kind = "ridge"
        return ModelSpec(kind, n_features, window, *sizes, ridge_alpha=self.ridge_alpha)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EvalConfig:
        """Inverse of :meth:`to_dict`; missing keys take their defaults."""
        data = dict(data)
        nested = {"train": TrainConfig, "alignment": AlignmentConfig}
        for key, value in data.items():
            if key in nested:
                data[key] = nested[key](**value)
            elif isinstance(value, list):
                data[key] = tuple(value)
        return cls(**data)

    @classmethod
    def profile(cls, name: str) -> EvalConfig:
        """``"full"`` (the thesis protocol), ``"cpu"`` (about two hours on one CPU core, on
        the full dataset) or ``"quick"`` (minutes on two CPU cores)."""
        if name not in PROFILES:
            raise ValueError(f"unknown profile {name!r}, expected one of {sorted(PROFILES)}")
        return PROFILES[name]


PROFILES: dict[str, EvalConfig] = {
    # The thesis protocol, plus the compact LSTM (32/16) distilled from the thesis LSTM.
    "full": EvalConfig(distill_kind="lstm"),
    # What one CPU core does in about 1.5 hours on the full dataset (88 min measured): the compact GRU (32)
    # swept over the thesis' windows (5..60 step 5), and at window 40 a reduced LSTM
    # (128/64, the thesis' layer pattern, 18x the GRU's parameters) beside ridge and
    # linear regression, and the compact LSTM (32/16, 10.6x fewer parameters than the
    # reduced LSTM) distilled from it.
    "cpu": EvalConfig(
        windows=tuple(range(5, 61, 5)),
        iterations=2,
        distill_kind="lstm",
        sweep_models=("gru",),
        train=TrainConfig(epochs=40, learning_rate=1e-3),
        lstm_recurrent=(128, 64),
        lstm_dense=(32, 16, 8),
        gru_recurrent=(32,),
        gru_dense=(16,),
    ),
    "quick": EvalConfig(
        windows=(5, 20, 40),
        iterations=1,
        train=TrainConfig(epochs=30),
        lstm_recurrent=(32, 16),
        lstm_dense=(16, 8, 4),
        gru_recurrent=(16,),
        gru_dense=(8,),
        label_stride=3,
        latency_repeats=3,
    ),
}


# --------------------------------------------------------------------------- data


def load_runs(
    dataset_dir: str | os.PathLike[str], config: EvalConfig | None = None
) -> list[AlignedRun]:
    """Read, align and order the runs of a dataset directory as ``config`` says."""
    config = config or EvalConfig()
    runs = align_files(list_runs(dataset_dir), config.alignment)
    if config.run_order == "meta":
        runs.sort(
            key=lambda r: (
                r.meta.get("run_index", float("inf")),
                str((r.meta.get("object") or {}).get("name", "")),
                r.name,
            )
        )
    elif config.run_order != "name":
        raise ValueError(f"run_order must be 'name' or 'meta', got {config.run_order!r}")
    return runs[: config.max_runs] if config.max_runs else runs


def windows_for(runs: Sequence[AlignedRun], window: int, config: EvalConfig) -> WindowSet:
    """The windows of ``runs`` with the configured label subsampling."""
    windows = make_windows(runs, window)
    if config.label_stride > 1:
        windows = windows.select(np.arange(0, len(windows), config.label_stride))
    return windows


# --------------------------------------------------------------------------- folds


@dataclass(frozen=True)
class Fold:
    """Window indices of one rolling fold; ``n_purged`` training windows were removed
    because they shared sample rows with the validation windows."""

    index: int
    train: np.ndarray
    val: np.ndarray
    n_purged: int


def assert_no_leakage(windows: WindowSet, train: np.ndarray, val: np.ndarray) -> None:
    """Raise AssertionError unless every training window precedes every validation window
    and no sample row is read by both."""
    if len(train) and len(val) and train.max() >= val.min():
        raise AssertionError(f"training window {train.max()} is not before validation {val.min()}")
    assert_disjoint_rows(windows.select(train), windows.select(val))


def assert_disjoint_rows(train: WindowSet, val: WindowSet) -> None:
    """Raise AssertionError if any sample row is read by a window of both sets (which
    must share their sample matrix)."""
    if train.samples is not val.samples:
        raise ValueError("the window sets do not share one sample matrix")
    shared = np.intersect1d(train.covered_rows(), val.covered_rows())
    if len(shared):
        raise AssertionError(f"{len(shared)} sample rows shared by training and validation")


def distillation_windows(
    windows: WindowSet, train: np.ndarray, teacher: YawModel, stride: int = 2
) -> WindowSet:
    """Training windows for a compact model that learns from a teacher (distillation).

    In each run of the training windows ``train``, one window ends at every ``stride``-th
    row from the first row with a full history up to the run's last training label, and at
    every training label. Windows at a label keep the camera's yaw; the others get the
    teacher's prediction [rad]. No window reads past a training label's row, so the set
    reads no row that the training windows do not precede (no leakage into validation).
    """
    if stride < 1:
        raise ValueError(f"stride must be a positive row count, got {stride}")
    labelled = windows.select(train)
    ends = [labelled.end_row]
    for run in np.unique(labelled.run_id):
        first = windows.run_start[run] + windows.window - 1
        last = labelled.end_row[labelled.run_id == run].max()
        ends.append(np.arange(first, last + 1, stride))
    end_row = np.unique(np.concatenate(ends))
    run_id = np.searchsorted(windows.run_start, end_row, side="right") - 1
    dense = dataclasses.replace(
        labelled,
        end_row=end_row,
        y=np.zeros(len(end_row)),
        run_id=run_id,
        label_t_s=np.full(len(end_row), np.nan),
    )
    batch = 8192
    y = np.concatenate(
        [teacher.predict(dense.gather(np.arange(i, min(i + batch, len(dense)))))
         for i in range(0, len(dense), batch)]
    )  # fmt: skip
    at_label = np.searchsorted(end_row, labelled.end_row)
    y[at_label] = labelled.y
    dense.label_t_s[at_label] = labelled.label_t_s  # the others stay NaN: no camera frame
    return dataclasses.replace(dense, y=y)


def rolling_folds(windows: WindowSet, n_splits: int = 4) -> list[Fold]:
    """TimeSeriesSplit folds over the time-ordered windows, purged of shared rows."""
    if len(windows) <= n_splits:
        raise ValueError(f"{len(windows)} windows are too few for {n_splits} rolling folds")
    folds = []
    splits = TimeSeriesSplit(n_splits=n_splits).split(np.arange(len(windows)))
    for k, (train, val) in enumerate(splits):
        val_rows = np.zeros(len(windows.samples) + 1, dtype=np.int64)
        val_rows[windows.covered_rows(val) + 1] = 1
        read = np.cumsum(val_rows)  # read[r] = validation rows before row r
        start, end = windows.start_row[train], windows.end_row[train]
        kept = train[read[end + 1] - read[start] == 0]
        if not len(kept):
            raise ValueError(
                f"fold {k}: no training window left after purging; use a smaller window"
            )
        assert_no_leakage(windows, kept, val)
        folds.append(Fold(k, kept, val, len(train) - len(kept)))
    return folds


def regression_metrics(y_true: np.ndarray, y_pred: np.ndarray) -> dict[str, float]:
    """scikit-learn MAE [rad], MSE [rad²], R² and explained variance."""
    return {
        "mae": float(mean_absolute_error(y_true, y_pred)),
        "mse": float(mean_squared_error(y_true, y_pred)),
        "r2": float(r2_score(y_true, y_pred)),
        "ev": float(explained_variance_score(y_true, y_pred)),
    }


# --------------------------------------------------------------------------- cross-validation


@dataclass
class FitResult:
    """One trained model of the cross-validation and its validation scores; ``kind`` is
    the model's name (its kind, or ``{kind}_distilled``)."""

    kind: str
    window: int
    fold: int
    iteration: int
    seed: int
    metrics: dict[str, float]
    n_train: int
    n_val: int
    n_purged: int
    history: TrainHistory
    val_index: np.ndarray
    y_pred: np.ndarray
    ridge_alpha: float | None = None
    """The ridge penalty of a ridge fit (chosen per fold for ``ridge_tuned``, see
    ``EvalConfig.epoch_selection``)."""


@dataclass
class CVResult:
    """All fits of one (model, window); ``final_model`` is the model of ``final_fit``, the
    last fold's iteration 0 (trained on the most data). ``models`` holds every fit's model
    by (fold, iteration) when :func:`cross_validate` was asked to keep them."""

    fits: list[FitResult]
    final_model: YawModel
    final_fit: FitResult
    models: dict[tuple[int, int], YawModel] = field(default_factory=dict)


def cross_validate(
    windows: WindowSet,
    spec: ModelSpec,
    config: EvalConfig,
    *,
    device: str = "auto",
    seed: int = 0,
    progress: bool = True,
    teachers: dict[tuple[int, int], YawModel] | None = None,
    name: str | None = None,
    keep_models: bool = False,
    iterations: Sequence[int] | None = None,
) -> CVResult:
    """Train and score ``spec`` on every rolling fold, ``config.iterations`` times each.

    With ``teachers`` (the (fold, iteration) models of another cross-validation), each fit
    trains on :func:`distillation_windows` labelled by its teacher. ``name`` names the
    fits (default: the kind); ``keep_models`` keeps every fit's model in the result.
    ``name="ridge_tuned"`` fits a ridge per ``config.ridge_alphas`` on every fold and keeps
    the one with the lowest validation MAE. ``iterations``: which of the iterations to run
    (default all; fit seeds depend on the iteration index, not on this choice).
    Deterministic (linear) models run iteration 0 only.
    """
    name = name or spec.kind
    folds = rolling_folds(windows, config.n_splits)
    its = list(range(config.iterations) if iterations is None else iterations)
    if spec.kind in LINEAR_KINDS:
        its = [0] if 0 in its else []
    if not its:
        raise ValueError(f"{name}: no iteration to run")
    fits: list[FitResult] = []
    models: dict[tuple[int, int], YawModel] = {}
    final, final_fit = None, None
    bar = tqdm(
        total=len(folds) * len(its),
        desc=f"{name} w={spec.window} folds",
        disable=not progress,
    )
    for fold in folds:
        train, val = windows.select(fold.train), windows.select(fold.val)
        for it in its:
            fit_seed = seed + 1000 * fold.index + it
            if teachers is not None:
                train = distillation_windows(
                    windows, fold.train, teachers[fold.index, it], config.distill_stride
                )
                assert_disjoint_rows(train, val)
            candidates = (
                [dataclasses.replace(spec, ridge_alpha=a) for a in config.ridge_alphas]
                if name == "ridge_tuned" else [spec]
            )  # fmt: skip
            if len(candidates) > 1 and config.epoch_selection == "inner":
                candidates = [_inner_choice(candidates, train, config.inner_fraction)]
            best = None
            for candidate in candidates:
                model, history = fit_selected(
                    candidate,
                    train,
                    val,
                    config=config.train,
                    eval_config=config,
                    device=device,
                    seed=fit_seed,
                    progress=progress,
                )
                y_pred = model.predict(val.gather())
                mae = float(np.mean(np.abs(y_pred - val.y)))
                if best is None or mae < best[0]:
                    best = (mae, candidate, model, history, y_pred)
            assert best is not None
            _, chosen, model, history, y_pred = best
            fit = FitResult(
                kind=name,
                window=spec.window,
                fold=fold.index,
                iteration=it,
                seed=fit_seed,
                metrics=regression_metrics(val.y, y_pred),
                n_train=len(train),
                n_val=len(fold.val),
                n_purged=fold.n_purged,
                history=history,
                val_index=fold.val,
                y_pred=y_pred,
                ridge_alpha=chosen.ridge_alpha if chosen.kind == "ridge" else None,
            )
            fits.append(fit)
            if keep_models:
                models[fold.index, it] = model
            if fold is folds[-1] and it == its[0]:
                final, final_fit = model, fit
            bar.set_postfix(mae=f"{fits[-1].metrics['mae']:.4f}")
            bar.update()
    bar.close()
    assert final is not None and final_fit is not None
    return CVResult(fits, final, final_fit, models)


def inner_split(train: WindowSet, fraction: float) -> tuple[WindowSet, WindowSet]:
    """The last ``fraction`` of ``train``'s camera-labelled windows in time (the inner
    validation block) and the windows before it that share no sample row with it.

    Only windows with a camera frame (a finite ``label_t_s``) validate: in
    :func:`distillation_windows` the others carry the teacher's predictions."""
    order = np.argsort(train.end_row, kind="stable")
    labelled = order[np.isfinite(train.label_t_s[order])]
    if not len(labelled):
        raise ValueError("no camera-labelled window to choose the epoch on")
    inner_val = labelled[-max(1, round(fraction * len(labelled))):]
    first_row = train.start_row[inner_val].min()
    inner_train = order[train.end_row[order] < first_row]
    if not len(inner_train):
        raise ValueError("no training window is left before the inner validation block")
    return train.select(np.sort(inner_train)), train.select(np.sort(inner_val))


def _inner_choice(candidates: list[ModelSpec], train: WindowSet, fraction: float) -> ModelSpec:
    """The candidate (a ridge penalty) with the lowest MAE on :func:`inner_split`'s block."""
    inner_train, inner_val = inner_split(train, fraction)
    maes = []
    for candidate in candidates:
        model, _ = fit_model(candidate, inner_train)
        maes.append(window_mae(model, inner_val))
    return candidates[int(np.argmin(maes))]


def fit_selected(
    spec: ModelSpec,
    train: WindowSet,
    val: WindowSet,
    *,
    config: TrainConfig,
    eval_config: EvalConfig,
    device: str = "auto",
    seed: int = 0,
    progress: bool = False,
) -> tuple[YawModel, TrainHistory]:
    """:func:`fit_model` with a recurrent model's epoch chosen as
    ``eval_config.epoch_selection`` says (linear models have no epochs to choose).

    ``"inner"``: fit on :func:`inner_split`'s earlier windows, take the epoch with the
    lowest inner-validation MAE, then fit on all of ``train`` for that many epochs and keep
    the last; ``val`` is not used. The history is the final fit's training curve with the
    inner fit's validation curve (up to the chosen epoch).
    """
    if eval_config.epoch_selection == "validation" or spec.kind not in RECURRENT_KINDS:
        return fit_model(spec, train, val, config=config, device=device, seed=seed,
                         progress=progress)
    inner_train, inner_val = inner_split(train, eval_config.inner_fraction)
    _, inner = fit_model(spec, inner_train, inner_val, config=config, device=device, seed=seed,
                         progress=progress)
    epochs = inner.best_epoch + 1
    model, history = fit_model(spec, train, None, config=dataclasses.replace(config, epochs=epochs),
                               device=device, seed=seed, progress=progress)
    history.val_loss = list(inner.val_loss[:epochs])
    history.best_epoch = inner.best_epoch
    history.seconds += inner.seconds
    return model, history


# --------------------------------------------------------------------------- sweep


@dataclass
class SweepResult:
    """What :func:`run_window_sweep` produced: every fit, the summary rows and the files."""

    out_dir: Path
    fits: list[FitResult]
    window_rows: list[dict[str, Any]]
    comparison_rows: list[dict[str, Any]]
    files: list[Path]


def _resolve(config: EvalConfig | None, profile: str, device: str) -> tuple[EvalConfig, str, str]:
    """The configuration (an explicit one makes the profile ``"custom"``) and the device."""
    if config is not None:
        profile = "custom"
    return config or EvalConfig.profile(profile), profile, str(resolve_device(device))


def _distinct(items: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    seen: dict[str, dict[str, Any]] = {}
    for item in items:
        seen.setdefault(json.dumps(item, sort_keys=True), item)
    return list(seen.values())


def _provenance(dataset_dir: Path, runs: Sequence[AlignedRun], **extra: Any) -> dict[str, Any]:
    return {
        "dataset_dir": str(dataset_dir),
        "runs": [r.name for r in runs],
        "run_digests": {r.name: r.digest() for r in runs},
        "device_seeds": sorted({int(r.meta["device_seed"]) for r in runs
                                if r.meta.get("device_seed") is not None}),
        # Each distinct simulated rig of the runs (pose live checks that it runs on one).
        "rigs": _distinct(rig for r in runs if (rig := rig_settings(r.meta)) is not None),
        "versions": {
            "python": platform.python_version(),
            "numpy": np.__version__,
            "torch": torch.__version__,
            "sklearn": sklearn.__version__,
        },
        **extra,
    }


def _write_summaries(
    out_dir: Path,
    fits: list[FitResult],
    architectures: dict[str, str],
    details: dict[str, dict[str, Any]],
    config: EvalConfig,
    runs: Sequence[AlignedRun],
) -> tuple[list[dict[str, Any]], list[dict[str, Any]], list[Path]]:
    """Window table, comparison table (with each compared kind's cost ``details``), the
    compared models' error by object (of ``runs``), per-fit CSVs and the sweep plots."""
    window_rows = report.summarize(
        f for f in fits if f.kind in config.sweep_models and f.window in config.windows
    )
    compared = [
        f for f in fits if f.window == config.compare_window and f.kind in config.compared_names
    ]
    comparison_rows = report.summarize(compared)
    for row in comparison_rows:
        row |= {"architecture": architectures[row["model"]], **details[row["model"]]}
    sweep_fits = [f for f in fits if config.sweep_models and f.kind == config.sweep_models[0]]
    files = [
        *report.write_window_tables(out_dir / "window_sweep", window_rows, architectures),
        *report.write_comparison_tables(
            out_dir / "model_comparison", comparison_rows, config.compare_window
        ),
        report.write_fits_csv(out_dir / "cv_results.csv", fits),
        report.write_history_csv(out_dir / "loss_history.csv", fits),
        report.plot_metrics_vs_window(out_dir / "metrics_vs_window.png", window_rows),
        report.plot_loss_curves(out_dir / "loss_curves.png", sweep_fits or fits),
    ]
    if compared:
        windows = windows_for(runs, config.compare_window, config)
        by_object = report.summarize_by_object(compared, windows, report.run_objects(runs))
        files += report.write_object_tables(
            out_dir / "error_by_object", by_object, config.compare_window)
    return window_rows, comparison_rows, files


_SWEEP_FILES = ("config.json", "alignment.csv", "cv_results.csv", "loss_history.csv",
                "window_sweep.md", "window_sweep.csv", "model_comparison.md",
                "model_comparison.csv", "error_by_object.md", "error_by_object.csv",
                "metrics_vs_window.png", "loss_curves.png", "models")


def sweep_outputs(out_dir: str | os.PathLike[str]) -> tuple[str, ...]:
    """Names in ``out_dir`` that :func:`run_window_sweep` writes (those present or not)."""
    plots = tuple(sorted(p.name for p in Path(out_dir).glob("predictions_w*.png")))
    return _SWEEP_FILES + plots


def run_window_sweep(
    dataset_dir: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    profile: str = "quick",
    device: str = "auto",
    seed: int = 0,
    *,
    config: EvalConfig | None = None,
    progress: bool = True,
    workers: int = 1,
) -> SweepResult:
    """Cross-validate the sweep models over the window sizes and the compared models at
    the comparison window; write tables, plots, models and ``config.json`` to ``out_dir``.

    ``config`` overrides the named ``profile``. ``workers`` > 1 spreads the iterations over
    that many processes (iteration i to process i mod ``workers``; this one runs iteration
    0, whose models are saved). The fits are the same as with one process when every
    process uses the same number of torch threads (each gets its share of the cores).
    """
    dataset_dir, out_dir = Path(dataset_dir), Path(out_dir)
    config, profile, device = _resolve(config, profile, device)
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    runs = load_runs(dataset_dir, config)
    out_dir.mkdir(parents=True, exist_ok=True)
    earlier = set_aside(out_dir, sweep_outputs(out_dir))
    if earlier is not None and progress:
        tqdm.write(f"moved the earlier sweep in {out_dir} to {earlier}")
    meta = _provenance(dataset_dir, runs, profile=profile, device=device, seed=seed)

    def write_config(**extra: Any) -> Path:
        return report.write_json(out_dir / "config.json", {
            **meta, "config": config.to_dict(), "workers": workers, **extra})

    files = [write_config()]
    files.append(report.write_alignment_csv(out_dir / "alignment.csv", runs))
    workers = min(workers, config.iterations)
    groups = [list(range(g, config.iterations, workers)) for g in range(workers)]
    pool = None
    if workers > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        threads = max(1, torch.get_num_threads() // workers)
        pool = ProcessPoolExecutor(max_workers=workers - 1,
                                   mp_context=multiprocessing.get_context("spawn"))
    try:
        futures = [pool.submit(_sweep_fits_worker, dataset_dir, config, device, seed, group,
                               threads) for group in groups[1:]] if pool else []
        before = torch.get_num_threads()
        if pool:
            torch.set_num_threads(threads)
        try:
            fits, architectures, details, more = _sweep(
                runs, config, device, seed, groups[0], out_dir, meta, progress)
        finally:
            torch.set_num_threads(before)
        worker_fits, failures = _collect_worker_fits(futures, groups[1:])
        fits += worker_fits
    finally:
        if pool:
            pool.shutdown(cancel_futures=True)
    files += more
    order = {(w, k): i for i, (w, k) in enumerate(_sweep_plan(config))}
    fits.sort(key=lambda f: (order[f.window, f.kind], f.fold, f.iteration))
    window_rows, comparison_rows, tables = _write_summaries(
        out_dir, fits, architectures, details, config, runs
    )
    files += tables
    if failures:  # the tables above keep what the other processes fitted
        write_config(missing_iterations=sorted(i for group, _ in failures for i in group))
        reasons = "; ".join(f"iterations {group}: {exc!r}" for group, exc in failures)
        raise RuntimeError(
            f"pose evaluate: a worker process failed ({reasons}); the tables in {out_dir} "
            f"hold the other iterations only (config.json: missing_iterations)")
    return SweepResult(out_dir, fits, window_rows, comparison_rows, files)


def _collect_worker_fits(
    futures: Sequence[Future[list[FitResult]]], groups: Sequence[list[int]]
) -> tuple[list[FitResult], list[tuple[list[int], BaseException]]]:
    """The fits of every worker that finished, and (its iterations, exception) for every
    one that raised or died (a killed worker process breaks the pool: the exception is a
    ``BrokenProcessPool``)."""
    fits: list[FitResult] = []
    failures: list[tuple[list[int], BaseException]] = []
    for group, future in zip(groups, futures, strict=True):
        try:
            fits += future.result()
        except Exception as exc:  # noqa: BLE001 (reported with the iterations it cost)
            failures.append((group, exc))
    return fits, failures


def _sweep_plan(config: EvalConfig) -> list[tuple[int, str]]:
    """(window, model name) of every cross-validation of the sweep, in running order."""
    plan: dict[int, list[str]] = {w: list(config.sweep_models) for w in config.windows}
    compare = plan.setdefault(config.compare_window, [])
    compare += [k for k in config.compared_names if k not in compare]
    return [(w, k) for w in sorted(plan) for k in plan[w]]


def _sweep_fits_worker(dataset_dir: Path, config: EvalConfig, device: str, seed: int,
                       iterations: list[int], threads: int) -> list[FitResult]:
    """A worker process's share of :func:`run_window_sweep`: the fits of ``iterations``."""
    torch.set_num_threads(threads)
    runs = load_runs(dataset_dir, config)
    return _sweep(runs, config, device, seed, iterations, None, {}, False)[0]


def _sweep(
    runs: Sequence[AlignedRun],
    config: EvalConfig,
    device: str,
    seed: int,
    iterations: list[int],
    out_dir: Path | None,
    meta: dict[str, Any],
    progress: bool,
) -> tuple[list[FitResult], dict[str, str], dict[str, dict[str, Any]], list[Path]]:
    """Every cross-validation of the sweep for ``iterations``: (fits, architectures, cost
    details, files). With ``out_dir`` (the process that runs iteration 0) it also saves
    the compared models and the predictions plot, and measures the models' cost."""
    fits: list[FitResult] = []
    architectures: dict[str, str] = {}
    details: dict[str, dict[str, Any]] = {}  # cost figures per compared model
    files: list[Path] = []
    teachers: dict[tuple[int, int], YawModel] = {}
    windows = None
    plan = _sweep_plan(config)
    for step, (window, kind) in enumerate(plan):
        if windows is None or windows.window != window:
            windows = windows_for(runs, window, config)
        spec = config.spec(kind, windows.n_features, window)
        at_compare = window == config.compare_window
        distilled = at_compare and kind == config.distilled_name
        architectures[kind] = describe(spec) + (
            f", distilled from the {config.teacher.upper()}" if distilled else ""
        )
        if kind == "ridge_tuned":
            alphas = ", ".join(f"{a:g}" for a in config.ridge_alphas)
            where = ("on validation" if config.epoch_selection == "validation"
                     else "on the last training windows (inner)")
            architectures[kind] = f"ridge, alpha per fold from ({alphas}) {where}"
        if spec.kind in LINEAR_KINDS and 0 not in iterations:
            continue  # deterministic: fitted once, by the process that runs iteration 0
        result = cross_validate(
            windows, spec, config, device=device, seed=seed, progress=progress,
            teachers=teachers if distilled else None, name=kind,
            keep_models=at_compare and kind == config.teacher and bool(config.distill_kind),
            iterations=iterations,
        )  # fmt: skip
        if result.models:
            teachers = result.models
        fits += result.fits
        if out_dir is not None and at_compare and kind in config.compared_names:
            cost = model_cost(result.final_model, latency_repeats=config.latency_repeats)
            details[kind] = {
                "n_params": cost.n_params,
                "flops": cost.flops,
                "latency_ms": 1e3 * cost.latency_s,
            }
            path = out_dir / "models" / f"{kind}_w{window}.safetensors"
            path.parent.mkdir(exist_ok=True)
            last = rolling_folds(windows, config.n_splits)[result.final_fit.fold]
            extra = {**meta, "fold": result.final_fit.fold, "metrics": result.final_fit.metrics,
                     "train_spans_s": label_spans(windows.select(last.train)),
                     "alignment": dataclasses.asdict(config.alignment)}
            files.append(save_model(path, result.final_model, extra=extra))
        last_of_window = step == len(plan) - 1 or plan[step + 1][0] != window
        if out_dir is not None and at_compare and last_of_window:
            files.append(
                report.plot_predictions(
                    out_dir / f"predictions_w{window}.png", windows,
                    [f for f in fits if f.window == window and f.fold == config.n_splits - 1],
                )
            )  # fmt: skip
    return fits, architectures, details, files


# --------------------------------------------------------------------------- train / evaluate


@dataclass
class TrainReport:
    """A trained and saved model with its validation scores."""

    model_path: Path
    metrics: dict[str, float]
    history: TrainHistory
    n_train: int
    n_val: int


def train_model(
    dataset_dir: str | os.PathLike[str],
    model_path: str | os.PathLike[str],
    *,
    kind: str = "lstm",
    window: int = 40,
    profile: str = "quick",
    device: str = "auto",
    seed: int = 0,
    config: EvalConfig | None = None,
    progress: bool = True,
    teacher_path: str | os.PathLike[str] | None = None,
) -> TrainReport:
    """Train one model on every block but the last of the rolling split, choose its epoch as
    ``config.epoch_selection`` says (by default the best on the last block), score it on
    the last block, and save it to ``model_path`` (``.safetensors`` + ``.json``).

    Sizes and optimiser settings come from ``config`` (default: the named ``profile``).
    ``kind`` may be the configuration's distilled name (``"lstm_distilled"``): that
    compact model then trains on :func:`distillation_windows` labelled by the saved
    ``teacher_path`` model, which should have been trained the same way (``pose train``
    on the same dataset and window).
    """
    config, profile, device = _resolve(config, profile, device)
    if kind.endswith("_distilled") and kind != config.distilled_name:
        raise ValueError(
            f"model {kind!r} is not this configuration's distilled model "
            f"({config.distilled_name}); the cpu and full profiles distil an LSTM"
        )
    if (kind == config.distilled_name) != (teacher_path is not None):
        raise ValueError(
            f"model {kind!r}: a teacher model is needed for the distilled model "
            f"{config.distilled_name!r}, and for no other"
        )
    runs = load_runs(dataset_dir, config)
    windows = windows_for(runs, window, config)
    fold = rolling_folds(windows, config.n_splits)[-1]
    train, val = windows.select(fold.train), windows.select(fold.val)
    spans = label_spans(train)
    if teacher_path is not None:
        teacher = load_model(teacher_path)
        taught = read_json_mapping(sidecar_path(teacher_path)).get("extra", {})
        seen = taught.get("train_spans_s")
        if seen is None:
            raise ValueError(
                f"teacher {teacher_path}: its sidecar does not list the labels it was trained "
                f"on (extra.train_spans_s), so it may have seen the validation runs; train it "
                f"with this version's `pose train`"
            )
        taught_with = taught.get("config")
        chosen = taught_with.get("epoch_selection", "validation") \
            if isinstance(taught_with, dict) else "validation"
        if config.epoch_selection == "inner" and chosen != "inner":
            raise ValueError(
                f"teacher {teacher_path} chose its epoch on the validation block "
                f"(extra.config.epoch_selection {chosen!r}); a student that never looks at "
                f"that block needs a teacher trained with epoch_selection 'inner'"
            )
        leaked = sorted({val.run_names[r] for r in np.unique(val.run_id[in_spans(val, seen)])})
        if leaked:
            raise ValueError(
                f"teacher {teacher_path} was trained on validation labels of run(s) {leaked} "
                f"of this split; train it on the same dataset, profile and run order"
            )
        if (teacher.spec.window, teacher.spec.n_features) != (window, windows.n_features) or (
            teacher.feature_names and teacher.feature_names != windows.feature_names
        ):
            raise ValueError(
                f"teacher {teacher_path} reads {teacher.spec.window} rows of "
                f"{teacher.feature_names or teacher.spec.n_features}; the dataset's windows are "
                f"{window} rows of {windows.feature_names}"
            )
        train = distillation_windows(windows, fold.train, teacher, config.distill_stride)
    spec = config.spec(kind, windows.n_features, window)
    model, history = fit_selected(spec, train, val, config=config.train, eval_config=config,
                                  device=device, seed=seed, progress=progress)
    metrics = regression_metrics(val.y, model.predict(val.gather()))
    extra = _provenance(
        Path(dataset_dir), runs, profile=profile, device=device, seed=seed, metrics=metrics,
        best_epoch=history.best_epoch, config=config.to_dict(),
        teacher=None if teacher_path is None else str(teacher_path),
        train_spans_s=spans, alignment=dataclasses.asdict(config.alignment),
    )  # fmt: skip
    path = save_model(model_path, model.to("cpu"), extra=extra)
    return TrainReport(path, metrics, history, len(train), len(val))


def label_spans(windows: WindowSet) -> dict[str, list[float]]:
    """Per run, the first and last label time [s] of ``windows`` (a model's training set;
    a rolling split's training labels are contiguous within each run)."""
    spans = {}
    for r in np.unique(windows.run_id):
        t = windows.label_t_s[windows.run_id == r]
        if np.isfinite(t).any():  # distillation windows without a camera frame carry NaN
            spans[windows.run_names[r]] = [float(np.nanmin(t)), float(np.nanmax(t))]
    return spans


def in_spans(windows: WindowSet, spans: dict[str, list[float]]) -> np.ndarray:
    """Which labels of ``windows`` lie within the :func:`label_spans` ``spans``."""
    names = np.asarray(windows.run_names)[windows.run_id]
    inside = np.zeros(len(windows), dtype=bool)
    for name, (t0, t1) in spans.items():
        inside |= (names == name) & (windows.label_t_s >= t0) & (windows.label_t_s <= t1)
    return inside


@dataclass
class EvaluationResult:
    """Scores of a saved model on a dataset: over every label (training runs included),
    over the labels outside its training spans (``None`` when its sidecar does not say),
    per run."""

    metrics: dict[str, float]
    per_run: dict[str, dict[str, float]]
    n_labels: int
    files: list[Path] = field(default_factory=list)
    metrics_unseen: dict[str, float] | None = None
    """Scores on the labels outside the model's training spans (its sidecar's
    ``train_spans_s``); None when the sidecar does not say. For a ``pose train`` model on
    its own dataset these are its validation block, which chose its epoch (optimistic, as
    the thesis protocol's scores are), plus the windows purged at the block's edge."""
    trained_on: list[str] | None = None
    """Runs with training labels."""


def evaluate_model(
    model_path: str | os.PathLike[str],
    dataset_dir: str | os.PathLike[str],
    out_dir: str | os.PathLike[str] | None = None,
    *,
    config: EvalConfig | None = None,
) -> EvaluationResult:
    """Score a saved model on every label of a dataset (alignment and run order from
    ``config``; by default the alignment the model was trained with, from its sidecar), and
    apart on the labels it was not trained on (outside the training spans its sidecar
    lists). With ``out_dir``: ``metrics.json``, ``predictions.csv``, ``predictions.png``."""
    model = load_model(model_path)
    stored = read_json_mapping(sidecar_path(model_path)).get("extra", {})
    spans = stored.get("train_spans_s")
    if config is None:
        config = EvalConfig(alignment=stored_alignment(model_path))
    runs = load_runs(dataset_dir, dataclasses.replace(config, max_runs=None))
    digests = stored.get("run_digests")
    if spans is not None and isinstance(digests, dict):
        # A run of another dataset with the same name is not one the model was trained on.
        here = {r.name: r.digest() for r in runs}
        spans = {name: span for name, span in spans.items()
                 if name in here and digests.get(name) == here[name]}
    windows = make_windows(runs, model.spec.window)
    if model.feature_names and windows.feature_names != model.feature_names:
        raise ValueError(
            f"{model_path} was trained on features {model.feature_names}, the dataset "
            f"{dataset_dir} has {windows.feature_names}"
        )
    y_pred = model.predict(windows.gather())
    per_run = {
        name: regression_metrics(windows.y[windows.run_id == k], y_pred[windows.run_id == k])
        for k, name in enumerate(windows.run_names)
        if (windows.run_id == k).sum() > 1
    }
    unseen = trained_on = None
    if spans is not None:
        mask = ~in_spans(windows, spans)
        unseen = regression_metrics(windows.y[mask], y_pred[mask]) if mask.sum() > 1 else None
        trained_on = sorted(spans)
    result = EvaluationResult(regression_metrics(windows.y, y_pred), per_run, len(windows),
                              metrics_unseen=unseen, trained_on=trained_on)
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        summary = {"model": str(model_path), "metrics_all_labels": result.metrics,
                   "metrics_outside_training_spans": unseen, "trained_on": trained_on, "per_run": per_run}
        result.files = [
            report.write_json(out_dir / "metrics.json", summary),
            report.write_predictions_csv(out_dir / "predictions.csv", windows, y_pred),
            report.plot_prediction_trace(
                out_dir / "predictions.png", windows, {model.spec.kind: y_pred}
            ),
        ]
    return result


def read_config(path: str | os.PathLike[str]) -> EvalConfig:
    """The :class:`EvalConfig` stored in a sweep's ``config.json``; ValueError naming the
    file and the key on a bad one."""
    stored = read_json_mapping(path, ("config",))["config"]
    if not isinstance(stored, dict):
        raise ValueError(f"{path}: key 'config' must be a JSON object, got {stored!r}")
    try:
        return EvalConfig.from_dict(stored)
    except (TypeError, ValueError) as err:  # an unknown or missing field, a bad value
        raise ValueError(f"{path}: key 'config': {err}") from None
