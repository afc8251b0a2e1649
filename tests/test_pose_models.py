"""Models: sizes and FLOPs, linear models equal scikit-learn, save/load and its errors."""

import json

import numpy as np
import pytest
import safetensors.torch
import torch
from sklearn.linear_model import LinearRegression, Ridge

from drake_tacto.learning.pose.align import align_run
from drake_tacto.learning.pose.models import (
    ModelSpec,
    RecurrentRegressor,
    TrainConfig,
    build_model,
    compact_spec,
    fit_model,
    flops_per_prediction,
    load_model,
    measure_latency_s,
    model_cost,
    resolve_device,
    save_model,
    sidecar_path,
)
from drake_tacto.learning.pose.synthetic import synthetic_run
from drake_tacto.learning.pose.windows import Standardizer, make_windows

TINY = {"lstm": ((8, 4), (4,)), "gru": ((6,), (3,)), "ridge": ((), ()), "linear": ((), ())}


@pytest.fixture(scope="module")
def windows():
    runs = [align_run(synthetic_run(s, n_modules=2, duration_s=3.0), f"r{s}") for s in range(2)]
    return make_windows(runs, 6)


def _spec(kind, windows):
    return ModelSpec(kind, windows.n_features, windows.window, *TINY[kind], ridge_alpha=0.5)


def test_parameter_counts_match_torch():
    spec = ModelSpec("lstm", 40, 40)  # thesis LSTM, four modules
    net = RecurrentRegressor(spec)
    model = build_model(spec, Standardizer(np.zeros(40), np.ones(40)))
    assert model.n_params == sum(p.numel() for p in net.parameters())
    lstm1 = 4 * 512 * (40 + 512) + 8 * 512
    lstm2 = 4 * 256 * (512 + 256) + 8 * 256
    head = 256 * 128 + 128 + 128 * 64 + 64 + 64 * 32 + 32 + 33
    assert model.n_params == lstm1 + lstm2 + 2 * (512 + 256) + head
    ridge = build_model(ModelSpec("ridge", 40, 40), model.standardizer)
    assert ridge.n_params == 40 * 40 + 1


def test_compact_model_is_ten_times_smaller():
    thesis, compact = ModelSpec("lstm", 40, 40), compact_spec(40, 40)
    scaler = Standardizer(np.zeros(40), np.ones(40))
    big, small = build_model(thesis, scaler), build_model(compact, scaler)
    assert big.n_params >= 10 * small.n_params
    assert flops_per_prediction(thesis) >= 10 * flops_per_prediction(compact)


def test_flops_by_hand():
    # LSTM F=2, h=3, window 4: steps 4 * (2*4*3*(2+3) + 8*3 + 9*3), LayerNorm 7*3 at the
    # last step, dense 3->2 with ReLU 2*3*2 + 2*2, output 2*2 + 1.
    assert flops_per_prediction(ModelSpec("lstm", 2, 4, (3,), (2,))) == 4 * 171 + 21 + 16 + 5
    # GRU step 2*3*3*(2+3) + 6*3 + 8*3 = 132; no dense layer, output 2*3 + 1.
    assert flops_per_prediction(ModelSpec("gru", 2, 4, (3,), ())) == 4 * 132 + 21 + 7
    # Two layers: the first LayerNorm runs at every step.
    two = ModelSpec("gru", 2, 4, (3, 3), ())
    assert flops_per_prediction(two) == 4 * 132 + 4 * 21 + 4 * (2 * 3 * 3 * 6 + 42) + 21 + 7
    assert flops_per_prediction(ModelSpec("linear", 40, 10)) == 2 * 400


@pytest.mark.parametrize("kind, sk", [("ridge", Ridge(alpha=0.5)), ("linear", LinearRegression())])
def test_linear_models_equal_sklearn(windows, kind, sk):
    model, history = fit_model(_spec(kind, windows), windows)
    x = Standardizer.fit_windows(windows).apply(windows).flat()
    sk.fit(x, windows.y)
    np.testing.assert_allclose(model.predict(windows.gather()), sk.predict(x), atol=1e-6)
    assert history.train_loss and history.best_epoch == 0


@pytest.mark.parametrize("kind", ["lstm", "gru", "ridge", "linear"])
def test_save_load_round_trip(tmp_path, windows, kind):
    model, _ = fit_model(_spec(kind, windows), windows, config=TrainConfig(epochs=1), device="cpu")
    path = save_model(tmp_path / f"{kind}.safetensors", model, extra={"note": "test"})
    assert json.loads(sidecar_path(path).read_text())["extra"] == {"note": "test"}
    back = load_model(path)
    assert back.spec == model.spec
    assert back.feature_names == windows.feature_names
    np.testing.assert_array_equal(back.standardizer.mean, model.standardizer.mean)
    x = windows.gather()
    np.testing.assert_allclose(back.predict(x), model.predict(x), rtol=1e-6, atol=1e-7)


def test_wrong_shape_names_file_and_tensor(tmp_path, windows):
    model, _ = fit_model(_spec("gru", windows), windows, config=TrainConfig(epochs=1), device="cpu")
    path = save_model(tmp_path / "m.safetensors", model)
    sidecar = json.loads(sidecar_path(path).read_text())
    sidecar["spec"]["recurrent"] = [7]
    sidecar_path(path).write_text(json.dumps(sidecar))
    with pytest.raises(
        ValueError,
        match=r"m\.safetensors: tensor 'net\.rnns\.0\.weight_ih_l0' has shape \(18, 20\), but the architecture in .*m\.json expects \(21, 20\)",
    ):
        load_model(path)


@pytest.mark.parametrize("tensor, value, message", [
    ("standardizer.std", 0.0, "holds 0.0 at flat index 3 (a standard deviation must be"),
    ("standardizer.mean", float("nan"), "holds nan at flat index 3"),
    ("coef", float("inf"), "holds inf at flat index 3"),
])
def test_non_finite_weights_or_a_zero_deviation_are_refused(tmp_path, windows, tensor, value,
                                                           message):
    model, _ = fit_model(_spec("ridge", windows), windows)
    path = save_model(tmp_path / "m.safetensors", model)
    info = json.loads(sidecar_path(path).read_text())
    del info["weights_sha256"]  # a hand-edited pair
    sidecar_path(path).write_text(json.dumps(info))
    tensors = safetensors.torch.load_file(path)
    assert tensor in tensors
    tensors[tensor].reshape(-1)[3] = value
    safetensors.torch.save_file(tensors, path)
    with pytest.raises(ValueError, match=rf"m\.safetensors: tensor '{tensor}' "
                                         + message.replace("(", r"\(").replace(".", r"\.")):
        load_model(path)


def test_weights_and_sidecar_from_different_saves_are_refused(tmp_path, windows):
    first, _ = fit_model(_spec("ridge", windows), windows)
    path = save_model(tmp_path / "m.safetensors", first)
    old_sidecar = sidecar_path(path).read_text()
    second, _ = fit_model(_spec("ridge", windows), windows.select(np.arange(len(windows) // 2)))
    save_model(path, second)
    sidecar_path(path).write_text(old_sidecar)  # as if the save stopped between its renames
    with pytest.raises(ValueError, match=r"m\.safetensors: its bytes do not match the digest"):
        load_model(path)


def test_missing_and_extra_tensors(tmp_path, windows):
    model, _ = fit_model(_spec("ridge", windows), windows)
    path = save_model(tmp_path / "m.safetensors", model)
    # A hand-made pair (no digest in the sidecar) still gets its tensors checked.
    info = json.loads(sidecar_path(path).read_text())
    del info["weights_sha256"]
    sidecar_path(path).write_text(json.dumps(info))
    tensors = safetensors.torch.load_file(path)
    safetensors.torch.save_file({k: v for k, v in tensors.items() if k != "intercept"}, path)
    with pytest.raises(ValueError, match=r"m\.safetensors: tensor 'intercept' is missing"):
        load_model(path)
    safetensors.torch.save_file({**tensors, "bogus": torch.zeros(2)}, path)
    with pytest.raises(ValueError, match=r"m\.safetensors: unexpected tensor 'bogus'"):
        load_model(path)
    sidecar = json.loads(sidecar_path(path).read_text())
    sidecar_path(path).write_text("{")
    with pytest.raises(ValueError, match=r"m\.json: not valid JSON"):
        load_model(path)
    sidecar_path(path).write_bytes(b"\xff\xfe")
    with pytest.raises(ValueError, match=r"m\.json: not valid JSON"):
        load_model(path)
    sidecar_path(path).write_text(json.dumps({k: v for k, v in sidecar.items()
                                              if k != "feature_names"}))
    with pytest.raises(ValueError, match=r"m\.json: missing key 'feature_names'"):
        load_model(path)
    sidecar_path(path).write_text(json.dumps({**sidecar, "spec": {"kind": "gru"}}))
    with pytest.raises(ValueError, match=r"m\.json: key 'spec' does not describe a model"):
        load_model(path)
    sidecar_path(path).unlink()
    with pytest.raises(ValueError, match="architecture sidecar .*m.json not found"):
        load_model(path)


def test_predict_checks_window_shape(windows):
    model, _ = fit_model(_spec("linear", windows), windows)
    with pytest.raises(ValueError, match=r"expected \(n, 6, 20\)"):
        model.predict(np.zeros((2, 5, 20), dtype=np.float32))


def test_latency_on_one_thread(windows):
    model, _ = fit_model(_spec("gru", windows), windows, config=TrainConfig(epochs=1), device="cpu")
    threads = torch.get_num_threads()
    assert measure_latency_s(model, repeats=2) > 0
    assert torch.get_num_threads() == threads
    cost = model_cost(model, latency_repeats=0)
    assert cost.n_params == model.n_params and np.isnan(cost.latency_s)


def test_resolve_device():
    assert resolve_device("cpu").type == "cpu"
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ValueError, match="'cpu', 'cuda' or 'auto'"):
        resolve_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            resolve_device("cuda")


def test_spec_validation():
    with pytest.raises(ValueError, match="not one of"):
        ModelSpec("transformer", 4, 4)
    assert ModelSpec("ridge", 4, 4).recurrent == ()
    assert ModelSpec.from_dict(ModelSpec("gru", 4, 4, (5,), (2,)).to_dict()) == ModelSpec(
        "gru", 4, 4, (5,), (2,)
    )


def test_weight_decay_shrinks_the_weights(windows):
    def weight_norm(decay):
        model, _ = fit_model(_spec("gru", windows), windows,
                             config=TrainConfig(epochs=6, batch_size=32, learning_rate=3e-3,
                                                weight_decay=decay), device="cpu", seed=1)
        return sum(float((t.float() ** 2).sum()) for t in model.weight_tensors().values())

    assert weight_norm(0.5) < 0.8 * weight_norm(0.0)


def test_a_fit_depends_on_its_seed_only(windows):
    """The same seed gives the same model whatever was trained before it in the process."""
    config = TrainConfig(epochs=2)
    spec = _spec("gru", windows)
    x = windows.gather()
    first, _ = fit_model(spec, windows, config=config, device="cpu", seed=7)
    fit_model(spec, windows, config=config, device="cpu", seed=8)
    torch.rand(100)  # unrelated use of the global generator
    again, _ = fit_model(spec, windows, config=config, device="cpu", seed=7)
    np.testing.assert_array_equal(first.predict(x), again.predict(x))
    other, _ = fit_model(spec, windows, config=config, device="cpu", seed=8)
    assert not np.array_equal(first.predict(x), other.predict(x))


def test_input_noise_is_seeded_and_changes_the_fit(windows):
    """Noise on the training inputs comes from the fit's seed: the same seed gives the same
    model, and the noisy fit differs from the clean one."""
    spec = _spec("gru", windows)
    x = windows.gather()

    def fit(noise):
        config = TrainConfig(epochs=2, batch_size=32, input_noise_std=noise)
        return fit_model(spec, windows, config=config, device="cpu", seed=3)[0].predict(x)

    noisy = fit(0.5)
    np.testing.assert_array_equal(noisy, fit(0.5))
    assert not np.allclose(noisy, fit(0.0))
    with pytest.raises(ValueError, match="input_noise_std"):
        TrainConfig(input_noise_std=-0.1)
