"""Cross-validation: leakage, metrics, tiny end-to-end training, the sweep and its outputs."""

import csv
import dataclasses
import json
import os

import numpy as np
import pytest
import torch
from sklearn.metrics import (
    explained_variance_score,
    mean_absolute_error,
    mean_squared_error,
    r2_score,
)

from drake_tacto.learning.pose import evaluate
from drake_tacto.learning.pose.evaluate import (
    EvalConfig,
    assert_disjoint_rows,
    assert_no_leakage,
    cross_validate,
    distillation_windows,
    evaluate_model,
    fit_selected,
    in_spans,
    inner_split,
    label_spans,
    load_runs,
    read_config,
    regression_metrics,
    rolling_folds,
    run_window_sweep,
    train_model,
    windows_for,
)
from drake_tacto.learning.pose.models import (
    ModelSpec,
    TrainConfig,
    fit_model,
    load_model,
    sidecar_path,
)
from drake_tacto.learning.pose.report import summarize
from drake_tacto.learning.pose.synthetic import write_synthetic_dataset
from drake_tacto.learning.pose.windows import make_windows

TINY = EvalConfig(
    windows=(5, 10),
    iterations=2,
    compare_window=10,
    train=TrainConfig(epochs=2, batch_size=64),
    lstm_recurrent=(8, 4),
    lstm_dense=(4,),
    gru_recurrent=(4,),
    gru_dense=(),
    label_stride=2,
    latency_repeats=1,
    distill_kind="lstm",
    distill_recurrent=(4,),
    distill_dense=(),
)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("yaw")
    objects = (("cyl57", 0.057), ("cyl80", 0.080))
    write_synthetic_dataset(out, objects=objects, runs_per_object=2, duration_s=4.0, n_modules=2)
    return out


@pytest.fixture(scope="module")
def runs(dataset):
    return load_runs(dataset, TINY)


def test_folds_do_not_leak(runs):
    windows = windows_for(runs, 20, dataclasses.replace(TINY, label_stride=1))
    folds = rolling_folds(windows, 4)
    assert len(folds) == 4
    assert sum(f.n_purged for f in folds) > 0  # some boundaries fall inside a run
    for fold in folds:
        assert fold.train.max() < fold.val.min()
        train_rows, val_rows = windows.covered_rows(fold.train), windows.covered_rows(fold.val)
        assert not np.intersect1d(train_rows, val_rows).size
        assert_no_leakage(windows, fold.train, fold.val)
    sizes = [len(f.val) for f in folds]
    assert max(sizes) - min(sizes) <= 1  # TimeSeriesSplit's equal validation blocks
    # Growing training sets: each fold trains on everything before its validation block.
    assert all(len(a.train) < len(b.train) for a, b in zip(folds, folds[1:], strict=False))
    last = folds[-1]
    with pytest.raises(AssertionError, match="sample rows shared"):
        assert_no_leakage(windows, np.arange(last.val.min()), last.val)
    with pytest.raises(AssertionError, match="is not before validation"):
        assert_no_leakage(windows, last.val, last.train)


def test_distillation_windows_keep_the_labels_and_stay_before_validation(runs):
    windows = windows_for(runs, 10, TINY)
    fold = rolling_folds(windows, 4)[1]
    train, val = windows.select(fold.train), windows.select(fold.val)
    teacher, _ = fit_model(ModelSpec("ridge", windows.n_features, 10), train, device="cpu")
    dense = distillation_windows(windows, fold.train, teacher, stride=3)
    assert_disjoint_rows(dense, val)
    assert dense.end_row.max() <= train.end_row.max() < val.start_row.min()
    # Every training label is kept with the camera's yaw, the rest carry the teacher's.
    at_label = np.searchsorted(dense.end_row, train.end_row)
    assert np.array_equal(dense.end_row[at_label], train.end_row)
    np.testing.assert_array_equal(dense.y[at_label], train.y)
    others = np.setdiff1d(np.arange(len(dense)), at_label)
    assert len(others) > len(train)  # label_stride 2 at ~13 rows per label: stride 3 adds more
    np.testing.assert_allclose(dense.y[others], teacher.predict(dense.gather(others)), atol=1e-9)
    # Windows stay inside their runs and have a full history.
    assert np.all(dense.start_row >= windows.run_start[dense.run_id])
    assert np.all(dense.end_row < windows.run_start[dense.run_id + 1])
    assert set(np.unique(dense.run_id)) == set(np.unique(train.run_id))
    with pytest.raises(ValueError, match="stride"):
        distillation_windows(windows, fold.train, teacher, stride=0)
    with pytest.raises(AssertionError, match="sample rows shared"):
        assert_disjoint_rows(distillation_windows(windows, np.arange(fold.val.max() + 1),
                                                  teacher), val)


def test_distillation_needs_a_compared_teacher():
    with pytest.raises(ValueError, match="teacher 'lstm' is not one of compare_models"):
        dataclasses.replace(TINY, compare_models=("gru", "ridge"))
    with pytest.raises(ValueError, match="distill_kind"):
        dataclasses.replace(TINY, distill_kind="ridge")


def test_metrics_equal_sklearn():
    rng = np.random.default_rng(1)
    y = np.pi / 2 + 0.2 * rng.standard_normal(300)
    p = y + 0.05 * rng.standard_normal(300) + 0.01
    m = regression_metrics(y, p)
    assert m["mae"] == mean_absolute_error(y, p)
    assert m["mse"] == mean_squared_error(y, p)
    assert m["r2"] == r2_score(y, p)
    assert m["ev"] == explained_variance_score(y, p)
    # and the textbook formulas, with the true labels as the reference
    e = p - y
    np.testing.assert_allclose(
        [m["mae"], m["mse"], m["r2"], m["ev"]],
        [np.abs(e).mean(), (e**2).mean(), 1 - (e**2).sum() / ((y - y.mean()) ** 2).sum(),
         1 - e.var() / y.var()], rtol=1e-12)


def test_tiny_training_loss_falls(runs):
    windows = windows_for(runs, 8, TINY)
    fold = rolling_folds(windows, 4)[-1]
    spec = ModelSpec("lstm", windows.n_features, 8, recurrent=(16, 8), dense=(8,))
    config = TrainConfig(epochs=8, batch_size=32, learning_rate=3e-3)
    model, history = fit_model(
        spec, windows.select(fold.train), windows.select(fold.val), config=config, device="cpu"
    )
    assert len(history.train_loss) == len(history.val_loss) == 8
    assert history.train_loss[-1] < 0.7 * history.train_loss[0]
    assert history.val_loss[history.best_epoch] == min(history.val_loss)
    # The kept weights are the best epoch's.
    val = windows.select(fold.val)
    mae = np.mean(np.abs(model.predict(val.gather()) - val.y))
    assert mae == pytest.approx(min(history.val_loss), rel=1e-4)


def test_window_sweep_in_two_processes_gives_the_same_fits(dataset, tmp_path):
    config = dataclasses.replace(TINY, windows=(10,), sweep_models=(), distill_kind=None,
                                 compare_models=("lstm", "ridge"))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the worker gets one thread too: the same arithmetic
    try:
        one = run_window_sweep(dataset, tmp_path / "one", "quick", "cpu", 7, config=config,
                               progress=False)
        two = run_window_sweep(dataset, tmp_path / "two", "quick", "cpu", 7, config=config,
                               progress=False, workers=2)
    finally:
        torch.set_num_threads(threads)
    key = [(f.kind, f.fold, f.iteration, f.seed) for f in one.fits]
    assert key == [(f.kind, f.fold, f.iteration, f.seed) for f in two.fits]
    assert sorted({f.iteration for f in two.fits if f.kind == "lstm"}) == [0, 1]
    for a, b in zip(one.fits, two.fits, strict=True):
        assert a.metrics == pytest.approx(b.metrics, rel=1e-6, abs=1e-9)
    assert (tmp_path / "two" / "models" / "lstm_w10.safetensors").is_file()
    with pytest.raises(ValueError, match="workers must be at least 1"):
        run_window_sweep(dataset, tmp_path / "x", config=config, workers=0)


def _dying_worker(*args: object) -> None:
    """Stands in for the sweep's worker in its spawned process, and dies there."""
    os._exit(3)


def test_a_dead_worker_keeps_the_main_process_fits(dataset, tmp_path, monkeypatch):
    """A worker process that dies (killed, out of memory) costs its iterations only: the
    tables of the others are written and the error names what is missing."""
    config = dataclasses.replace(TINY, windows=(10,), sweep_models=(), distill_kind=None,
                                 compare_models=("lstm", "ridge"))
    monkeypatch.setattr(evaluate, "_sweep_fits_worker", _dying_worker)
    out = tmp_path / "sweep"
    with pytest.raises(RuntimeError, match=r"worker process failed \(iterations \[1\]"):
        run_window_sweep(dataset, out, "quick", "cpu", 7, config=config, progress=False,
                         workers=2)
    meta = json.loads((out / "config.json").read_text())
    assert meta["missing_iterations"] == [1]
    with open(out / "cv_results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert {(r["model"], r["iteration"]) for r in rows} == {("lstm", "0"), ("ridge", "0")}
    assert len(rows) == 2 * TINY.n_splits


def test_a_new_sweep_sets_the_earlier_one_aside(dataset, tmp_path, monkeypatch):
    """A sweep that fails after its first file leaves the earlier sweep whole."""
    config = dataclasses.replace(TINY, windows=(10,), sweep_models=(), distill_kind=None,
                                 compare_models=("ridge",))
    run_window_sweep(dataset, tmp_path, "quick", "cpu", 7, config=config, progress=False)
    (tmp_path / "notes.txt").write_text("mine")
    before = {p.relative_to(tmp_path): p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    from drake_tacto.learning.pose import evaluate

    def broken(*args, **kwargs):
        raise RuntimeError("interrupted")

    monkeypatch.setattr(evaluate, "_sweep", broken)
    with pytest.raises(RuntimeError, match="interrupted"):
        run_window_sweep(dataset, tmp_path, "quick", "cpu", 8,
                         config=dataclasses.replace(config, compare_window=5), progress=False)
    kept = tmp_path / "replaced-0"
    for name, data in before.items():
        where = tmp_path if str(name) == "notes.txt" else kept
        assert (where / name).read_bytes() == data, name
    assert json.loads((tmp_path / "config.json").read_text())["seed"] == 8


def test_window_sweep_outputs(dataset, tmp_path):
    result = run_window_sweep(dataset, tmp_path, "quick", "cpu", 7, config=TINY, progress=False)
    # lstm at windows 5 and 10 (4 folds x 2 iterations), gru and the distilled lstm at 10
    # (x 2), ridge/ridge_tuned/linear x 1.
    assert len(result.fits) == 8 + 8 + 8 + 8 + 4 + 4 + 4
    assert [r["window"] for r in result.window_rows] == [5, 10]
    assert [r["model"] for r in result.comparison_rows] == [
        "lstm", "gru", "lstm_distilled", "ridge", "ridge_tuned", "linear"
    ]
    # ridge_tuned keeps, per fold, the penalty with the lowest validation MAE.
    windows = windows_for(load_runs(dataset, TINY), 10, TINY)
    folds = rolling_folds(windows, TINY.n_splits)
    for fit in [f for f in result.fits if f.kind == "ridge_tuned"]:
        train, val = windows.select(folds[fit.fold].train), windows.select(folds[fit.fold].val)
        maes = {}
        for alpha in TINY.ridge_alphas:
            m, _ = fit_model(ModelSpec("ridge", windows.n_features, 10, ridge_alpha=alpha), train)
            maes[alpha] = np.mean(np.abs(m.predict(val.gather()) - val.y))
        assert fit.ridge_alpha == min(maes, key=maes.get)
        assert fit.metrics["mae"] == pytest.approx(min(maes.values()), rel=1e-9)
    plain_ridge = {f.fold: f for f in result.fits if f.kind == "ridge"}
    assert all(f.metrics["mae"] <= plain_ridge[f.fold].metrics["mae"] + 1e-12
               for f in result.fits if f.kind == "ridge_tuned")
    student = [f for f in result.fits if f.kind == "lstm_distilled"]
    plain = {(f.fold, f.iteration): f for f in result.fits if f.kind == "gru"}
    assert all(f.n_train > plain[f.fold, f.iteration].n_train for f in student)
    assert load_model(tmp_path / "models" / "lstm_distilled_w10.safetensors").spec.recurrent == (4,)
    # The sweep's saved models list their training labels, so they can teach and be scored
    # on unseen labels.
    saved = json.loads(sidecar_path(tmp_path / "models" / "lstm_w10.safetensors").read_text())
    assert saved["extra"]["train_spans_s"]
    assert saved["extra"]["alignment"] == dataclasses.asdict(TINY.alignment)
    for name in [
        "config.json", "alignment.csv", "cv_results.csv", "loss_history.csv",
        "window_sweep.md", "window_sweep.csv", "model_comparison.md", "model_comparison.csv",
        "error_by_object.md", "error_by_object.csv",
        "metrics_vs_window.png", "loss_curves.png", "predictions_w10.png",
        "models/lstm_w10.safetensors", "models/ridge_w10.json",
    ]:  # fmt: skip
        assert (tmp_path / name).is_file(), name
    assert read_config(tmp_path / "config.json") == TINY
    stored = json.loads((tmp_path / "config.json").read_text())
    bad = tmp_path / "bad_config.json"
    bad.write_text(json.dumps({**stored, "config": {**stored["config"], "windowz": [5]}}))
    with pytest.raises(ValueError, match=r"bad_config\.json: key 'config': .*windowz"):
        read_config(bad)
    bad.write_text(json.dumps({k: v for k, v in stored.items() if k != "config"}))
    with pytest.raises(ValueError, match=r"bad_config\.json: missing key 'config'"):
        read_config(bad)
    md = (tmp_path / "window_sweep.md").read_text()
    assert "| Window | MAE | MSE | R² | EXP |" in md and " ± " in md
    assert "## LSTM: LSTM 8-4, dense 4" in md
    comparison = (tmp_path / "model_comparison.md").read_text()
    assert "| GRU (compact) | GRU 4 |" in comparison
    assert "| LSTM (compact), distilled | LSTM 4, distilled from the LSTM |" in comparison
    assert "| Ridge regressor, α tuned per fold | ridge, alpha per fold from (" in comparison
    assert ") on validation |" in comparison  # TINY selects on the validation block
    with (tmp_path / "cv_results.csv").open() as f:
        rows = list(csv.DictReader(f))
    seeds = {int(r["seed"]) for r in rows if r["model"] == "lstm"}
    assert seeds == {7 + 1000 * fold + it for fold in range(4) for it in range(2)}
    # Every CSV row is scikit-learn's metrics of that fit's stored predictions.
    by_key = {(r["model"], int(r["window"]), int(r["fold"]), int(r["iteration"])): r for r in rows}
    for fit in result.fits:
        y = windows_for(load_runs(dataset, TINY), fit.window, TINY).y[fit.val_index]
        row = by_key[fit.kind, fit.window, fit.fold, fit.iteration]
        assert float(row["mae"]) == pytest.approx(mean_absolute_error(y, fit.y_pred), rel=1e-12)
        assert float(row["r2"]) == pytest.approx(r2_score(y, fit.y_pred), rel=1e-12)
    lstm5 = [f for f in result.fits if f.kind == "lstm" and f.window == 5]
    summary = summarize(lstm5)[0]
    assert summary["mae_mean"] == pytest.approx(np.mean([f.metrics["mae"] for f in lstm5]))
    assert summary["r2_std"] == pytest.approx(np.std([f.metrics["r2"] for f in lstm5]))
    gru = next(r for r in result.comparison_rows if r["model"] == "gru")
    assert gru["n_params"] > 0 and gru["flops"] > 0 and gru["latency_ms"] > 0
    assert load_model(tmp_path / "models" / "gru_w10.safetensors").spec.recurrent == (4,)
    # The error by object: each fit's scikit-learn MAE on its validation windows of that
    # object (from the runs' metadata), averaged over the fits.
    with (tmp_path / "error_by_object.csv").open() as f:
        by_object = {(r["model"], r["object"]): r for r in csv.DictReader(f)}
    assert {o for _, o in by_object} == {"cyl57", "cyl80"}
    assert {m for m, _ in by_object} == {r["model"] for r in result.comparison_rows}
    objects = np.array([r.name.split("_")[1] for r in load_runs(dataset, TINY)])
    for (model, obj), row in by_object.items():
        maes, biases = [], []
        for fit in (f for f in result.fits if f.kind == model and f.window == 10):
            m = objects[windows.run_id[fit.val_index]] == obj
            if m.any():
                maes.append(mean_absolute_error(windows.y[fit.val_index][m], fit.y_pred[m]))
                biases.append(np.mean(fit.y_pred[m] - windows.y[fit.val_index][m]))
        assert int(row["n_fits"]) == len(maes) > 0
        assert float(row["mae_mean"]) == pytest.approx(np.mean(maes), rel=1e-9)
        assert float(row["mae_std"]) == pytest.approx(np.std(maes), rel=1e-9, abs=1e-12)
        assert float(row["bias_mean"]) == pytest.approx(np.mean(biases), rel=1e-9, abs=1e-12)
    assert "| Model | cyl57 | cyl80 |" in (tmp_path / "error_by_object.md").read_text()


def test_train_then_evaluate(dataset, tmp_path):
    report = train_model(
        dataset, tmp_path / "gru.safetensors", kind="gru", window=10, config=TINY,
        device="cpu", progress=False,
    )  # fmt: skip
    assert report.model_path.is_file() and set(report.metrics) == {"mae", "mse", "r2", "ev"}
    assert len(report.history.train_loss) == 2
    result = evaluate_model(report.model_path, dataset, tmp_path / "eval")
    assert result.n_labels > 0 and len(result.per_run) == 4
    # The sidecar lists the training labels: the unseen score is the last block's alone,
    # the very labels train_model validated on.
    windows = windows_for(load_runs(dataset, TINY), 10, TINY)
    last = rolling_folds(windows, TINY.n_splits)[-1]
    train, val = windows.select(last.train), windows.select(last.val)
    assert result.trained_on == sorted({windows.run_names[k] for k in train.run_id})
    spans = label_spans(train)
    assert in_spans(train, spans).all() and not in_spans(val, spans).any()
    every = make_windows(load_runs(dataset, EvalConfig()), 10)  # every label, as evaluate scores
    unseen = ~in_spans(every, spans)
    y_pred = load_model(report.model_path).predict(every.gather())
    assert result.metrics_unseen == regression_metrics(every.y[unseen], y_pred[unseen])
    assert 0 < unseen.sum() < len(every)
    for name in ("metrics.json", "predictions.csv", "predictions.png"):
        assert (tmp_path / "eval" / name).is_file()
    # Another dataset names its runs alike: none of its labels is a training label.
    other = tmp_path / "other"
    write_synthetic_dataset(other, objects=(("cyl57", 0.057), ("cyl80", 0.080)),
                            runs_per_object=2, duration_s=4.0, n_modules=2, seed=1)
    assert sorted(p.name for p in other.glob("*.npz")) == sorted(p.name for p in
                                                               dataset.glob("*.npz"))
    elsewhere = evaluate_model(report.model_path, other)
    assert elsewhere.trained_on == [] and elsewhere.metrics_unseen == elsewhere.metrics


def test_train_a_distilled_model_from_a_saved_teacher(dataset, tmp_path):
    kw = {"window": 10, "config": TINY, "device": "cpu", "progress": False}
    teacher = train_model(dataset, tmp_path / "teacher.safetensors", kind="lstm", **kw)
    student = train_model(dataset, tmp_path / "student.safetensors", kind="lstm_distilled",
                          teacher_path=teacher.model_path, **kw)
    assert student.n_train > 2 * teacher.n_train and student.n_val == teacher.n_val
    model = load_model(student.model_path)
    assert model.spec.kind == "lstm" and model.spec.recurrent == TINY.distill_recurrent
    with pytest.raises(ValueError, match="teacher model is needed"):
        train_model(dataset, tmp_path / "s.safetensors", kind="lstm_distilled", **kw)
    with pytest.raises(ValueError, match="teacher model is needed"):
        train_model(dataset, tmp_path / "s.safetensors", kind="gru",
                    teacher_path=teacher.model_path, **kw)
    with pytest.raises(ValueError, match="not this configuration's distilled model"):
        train_model(dataset, tmp_path / "s.safetensors", kind="gru_distilled",
                    teacher_path=teacher.model_path, **kw)
    with pytest.raises(ValueError, match="teacher .* reads 10 rows"):
        train_model(dataset, tmp_path / "s.safetensors", kind="lstm_distilled",
                    teacher_path=teacher.model_path, **{**kw, "window": 8})
    # A student that never looks at the validation block refuses a teacher that chose its
    # epoch there, and takes one that did not.
    inner = {**kw, "config": dataclasses.replace(TINY, epoch_selection="inner")}
    with pytest.raises(ValueError, match="chose its epoch on the validation block"):
        train_model(dataset, tmp_path / "s.safetensors", kind="lstm_distilled",
                    teacher_path=teacher.model_path, **inner)
    inner_teacher = train_model(dataset, tmp_path / "t2.safetensors", kind="lstm", **inner)
    assert train_model(dataset, tmp_path / "s2.safetensors", kind="lstm_distilled",
                       teacher_path=inner_teacher.model_path, **inner).model_path.is_file()
    # A teacher that saw this split's validation runs, or does not say what it saw, is refused.
    sidecar = sidecar_path(teacher.model_path)
    info = json.loads(sidecar.read_text())
    last_run = load_runs(dataset, TINY)[-1].name  # holds the last block's validation labels
    info["extra"]["train_spans_s"][last_run] = [0.0, 1e9]
    sidecar.write_text(json.dumps(info))
    with pytest.raises(ValueError, match="trained on validation labels"):
        train_model(dataset, tmp_path / "s.safetensors", kind="lstm_distilled",
                    teacher_path=teacher.model_path, **kw)
    del info["extra"]["train_spans_s"]
    sidecar.write_text(json.dumps(info))
    with pytest.raises(ValueError, match="does not list the labels it was trained on"):
        train_model(dataset, tmp_path / "s.safetensors", kind="lstm_distilled",
                    teacher_path=teacher.model_path, **kw)
    assert not (tmp_path / "s.safetensors").exists()


def test_profiles():
    full = EvalConfig.profile("full")
    assert full.windows == tuple(range(5, 61, 5)) and full.n_splits == 4 and full.iterations == 6
    assert full.train == TrainConfig(epochs=400, batch_size=128, learning_rate=2.5e-4)
    assert full.lstm_recurrent == (512, 256) and full.lstm_dense == (128, 64, 32)
    assert EvalConfig.from_dict(full.to_dict()) == full
    with pytest.raises(ValueError, match="unknown profile"):
        EvalConfig.profile("medium")


def test_cli_refuses_a_distilled_model_without_its_profile(dataset, tmp_path, capsys):
    from drake_tacto.cli import main

    out = tmp_path / "student.safetensors"
    args = ["pose", "train", str(dataset), "--model", "lstm_distilled", "--out", str(out)]
    assert main([*args, "--profile", "quick"]) == 2
    assert "not this configuration's distilled model" in capsys.readouterr().err
    assert main([*args, "--profile", "cpu"]) == 2  # no --teacher
    assert "teacher model is needed" in capsys.readouterr().err
    assert not out.exists()


def test_cli_epoch_selection_reaches_the_saved_model(dataset, tmp_path):
    from drake_tacto.cli import main

    for choice in ("inner", None):
        out = tmp_path / f"ridge_{choice}.safetensors"
        extra = ["--epoch-selection", choice] if choice else []
        assert main(["pose", "train", str(dataset), "--model", "ridge", "--window", "10",
                     "--out", str(out), *extra]) == 0
        saved = json.loads(sidecar_path(out).read_text())["extra"]
        assert saved["config"]["epoch_selection"] == (choice or "validation")
        assert saved["profile"] == ("custom" if choice else "quick")


def test_inner_epoch_selection_never_looks_at_the_validation_block(dataset):
    config = dataclasses.replace(TINY, epoch_selection="inner", iterations=1,
                                 train=TrainConfig(epochs=4, batch_size=64))
    windows = windows_for(load_runs(dataset, config), 10, config)
    fold = rolling_folds(windows, config.n_splits)[1]
    train, val = windows.select(fold.train), windows.select(fold.val)
    inner_train, inner_val = inner_split(train, config.inner_fraction)
    assert_disjoint_rows(inner_train, inner_val)
    assert inner_val.end_row.min() > inner_train.end_row.max()
    assert len(inner_val) == round(config.inner_fraction * len(train))
    spec = config.spec("gru", windows.n_features, 10)
    model, history = fit_selected(spec, train, val, config=config.train, eval_config=config,
                                  device="cpu", seed=3)
    # The epoch comes from the inner block; the model is a fresh fit on all training
    # windows for that many epochs: any validation block gives the same model.
    _, inner = fit_model(spec, inner_train, inner_val, config=config.train, device="cpu", seed=3)
    assert history.best_epoch == inner.best_epoch
    assert len(history.train_loss) == inner.best_epoch + 1
    other, _ = fit_selected(spec, train, val.select(np.arange(5)), config=config.train,
                            eval_config=config, device="cpu", seed=3)
    np.testing.assert_array_equal(model.predict(val.gather()), other.predict(val.gather()))
    with pytest.raises(ValueError, match="epoch_selection"):
        dataclasses.replace(TINY, epoch_selection="test")
    # On distillation windows only the camera-labelled ones validate.
    teacher, _ = fit_model(ModelSpec("ridge", windows.n_features, 10), train)
    dense = distillation_windows(windows, fold.train, teacher, stride=1)
    d_train, d_val = inner_split(dense, config.inner_fraction)
    assert np.isfinite(d_val.label_t_s).all()
    assert len(d_val) == round(config.inner_fraction * np.isfinite(dense.label_t_s).sum())
    assert_disjoint_rows(d_train, d_val)


def test_ridge_tuned_under_inner_selection_chooses_without_the_validation_block(dataset):
    config = dataclasses.replace(TINY, epoch_selection="inner", iterations=1)
    windows = windows_for(load_runs(dataset, config), 10, config)
    spec = config.spec("ridge_tuned", windows.n_features, 10)
    base = cross_validate(windows, spec, config, device="cpu", progress=False, name="ridge_tuned")
    folds = rolling_folds(windows, config.n_splits)
    for fit in base.fits:
        train = windows.select(folds[fit.fold].train)
        inner_train, inner_val = inner_split(train, config.inner_fraction)
        maes = {a: np.mean(np.abs(fit_model(ModelSpec("ridge", windows.n_features, 10,
                                                      ridge_alpha=a), inner_train)[0]
                                  .predict(inner_val.gather()) - inner_val.y))
                for a in config.ridge_alphas}
        assert fit.ridge_alpha == min(maes, key=maes.get)


def test_a_model_is_scored_with_the_alignment_it_was_trained_with(dataset, tmp_path):
    from drake_tacto.learning.pose.align import AlignmentConfig
    from drake_tacto.learning.pose.models import stored_alignment

    config = dataclasses.replace(TINY, alignment=AlignmentConfig(reference_module=1))
    report = train_model(dataset, tmp_path / "gru.safetensors", kind="gru", window=10,
                         config=config, device="cpu", progress=False)
    assert stored_alignment(report.model_path) == config.alignment
    result = evaluate_model(report.model_path, dataset)
    every = make_windows(load_runs(dataset, EvalConfig(alignment=config.alignment)), 10)
    y_pred = load_model(report.model_path).predict(every.gather())
    assert result.metrics == regression_metrics(every.y, y_pred)
    default = evaluate_model(report.model_path, dataset, config=EvalConfig())
    assert default.metrics != result.metrics  # module 0's rows are other rows


def test_only_a_recurrent_model_can_teach():
    with pytest.raises(ValueError, match="teacher must be one of .*'ridge'"):
        EvalConfig(distill_kind="lstm", compare_models=("lstm", "ridge"), teacher="ridge")


def test_prediction_plot_lays_the_runs_end_to_end_in_time(dataset, tmp_path):
    from drake_tacto.learning.pose.report import plot_prediction_trace, recording_time_s

    windows = windows_for(load_runs(dataset, TINY), 10, TINY)
    t = recording_time_s(windows, gap_s=1.0)
    assert np.all(np.diff(t) > 0), "one clock across the runs"
    first = windows.run_id == windows.run_id[0]
    np.testing.assert_array_equal(t[first], windows.label_t_s[first])
    for start in np.flatnonzero(np.diff(windows.run_id)) + 1:
        assert t[start] - t[start - 1] == pytest.approx(1.0)
        run = windows.run_id == windows.run_id[start]
        np.testing.assert_allclose(np.diff(t[run]), np.diff(windows.label_t_s[run]))
    path = plot_prediction_trace(tmp_path / "p.png", windows, {"ridge": windows.y})
    assert path.stat().st_size > 10_000
