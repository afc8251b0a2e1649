"""Yaw regressors: the thesis LSTM, a compact GRU, ridge and linear regression.

Every model maps a raw window (n, window, F) of aligned sample rows to the yaw [rad] at
the window's last row; it carries the standardizer fitted on its training fold.

- ``lstm``: thesis architecture, LSTM 512 -> LayerNorm -> LSTM 256 -> LayerNorm ->
  dense 128, 64, 32 (ReLU) -> scalar (sizes configurable in :class:`ModelSpec`).
- ``gru``: compact on-board model, GRU 64 -> LayerNorm -> dense 32 (ReLU) -> scalar,
  about 80x fewer parameters and FLOPs than the thesis LSTM (four modules, 40 features).
- ``ridge`` / ``linear``: scikit-learn Ridge / LinearRegression on the flattened,
  standardised window; stored as coefficient vector and intercept.

Recurrent nets train with the MAE (L1) loss and Adam, keeping the weights of the epoch
with the lowest validation loss. The output bias starts at the training-label mean so a
short run does not spend its epochs learning the 90° offset.

Cost figures (:func:`flops_per_prediction`) count a multiply-add as 2 FLOPs, every other
arithmetic op or activation as 1 FLOP: an LSTM step is ``8h(in+h) + 8h + 9h``, a GRU
step ``6h(in+h) + 6h + 8h``, a LayerNorm ``7h``, a dense layer ``2 in out + out`` (+ ``out``
for ReLU), a linear model ``2 x coefficients``. Input standardisation is not counted.

Files: ``<name>.safetensors`` holds the tensors (``net.*`` or ``coef``/``intercept``, plus
``standardizer.mean``/``standardizer.std``); ``<name>.json`` beside it holds the
architecture (:class:`ModelSpec`) and the input feature names. No pickle anywhere.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import json
import math
import os
import time
import timeit
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import safetensors
import safetensors.torch
import torch
from sklearn.linear_model import LinearRegression, Ridge
from threadpoolctl import threadpool_limits
from torch import nn
from tqdm.auto import tqdm

from drake_tacto.io import atomic_write, check_weights_digest, read_json_mapping, sha256_hex
from drake_tacto.learning.pose.align import AlignmentConfig
from drake_tacto.learning.pose.windows import Standardizer, WindowSet

RECURRENT_KINDS = ("lstm", "gru")
LINEAR_KINDS = ("ridge", "linear")
MODEL_KINDS = RECURRENT_KINDS + LINEAR_KINDS
MODEL_FORMAT = "drake_tacto.learning.pose.model"
MODEL_FORMAT_VERSION = 1


@dataclass(frozen=True)
class ModelSpec:
    """Everything needed to rebuild a model.

    Attributes:
        kind: ``"lstm"``, ``"gru"``, ``"ridge"`` or ``"linear"``.
        n_features: features per sample row (10 per module).
        window: rows per input window.
        recurrent: hidden size of each recurrent layer (each followed by a LayerNorm);
            default the thesis' (512, 256). Empty for linear kinds.
        dense: sizes of the ReLU dense layers before the scalar output; default the
            thesis' (128, 64, 32). Empty for linear kinds.
        ridge_alpha: L2 penalty of ``ridge`` (scikit-learn's ``alpha``), on standardised inputs.
    """

    kind: str
    n_features: int
    window: int
    recurrent: tuple[int, ...] = (512, 256)
    dense: tuple[int, ...] = (128, 64, 32)
    ridge_alpha: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in MODEL_KINDS:
            raise ValueError(f"model kind {self.kind!r} is not one of {MODEL_KINDS}")
        if self.n_features < 1 or self.window < 1:
            raise ValueError(f"n_features and window must be positive, got {self}")
        if self.kind in LINEAR_KINDS:
            object.__setattr__(self, "recurrent", ())
            object.__setattr__(self, "dense", ())
        else:
            object.__setattr__(self, "recurrent", tuple(int(h) for h in self.recurrent))
            object.__setattr__(self, "dense", tuple(int(d) for d in self.dense))
            if not self.recurrent or min(self.recurrent + self.dense) < 1:
                raise ValueError(f"{self.kind} needs positive layer sizes, got {self}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelSpec:
        """Inverse of :meth:`to_dict`."""
        return cls(**{**data, "recurrent": tuple(data["recurrent"]), "dense": tuple(data["dense"])})


def describe(spec: ModelSpec) -> str:
    """Short architecture text, e.g. ``"LSTM 512-256, dense 128-64-32"``."""
    if spec.kind == "ridge":
        return f"ridge, alpha={spec.ridge_alpha:g}"
    if spec.kind == "linear":
        return "least squares"
    text = f"{spec.kind.upper()} " + "-".join(map(str, spec.recurrent))
    return text + (", dense " + "-".join(map(str, spec.dense)) if spec.dense else "")


def compact_spec(n_features: int, window: int) -> ModelSpec:
    """The compact on-board model: GRU 64 -> LayerNorm -> dense 32 -> scalar."""
    return ModelSpec("gru", n_features, window, recurrent=(64,), dense=(32,))


class RecurrentRegressor(nn.Module):
    """Stacked LSTM/GRU layers, each followed by LayerNorm, then a ReLU dense head.

    Input (B, window, F) standardised rows; output (B,) yaw [rad] at the last row.
    """

    def __init__(self, spec: ModelSpec) -> None:
        super().__init__()
        cell = nn.LSTM if spec.kind == "lstm" else nn.GRU
        sizes = (spec.n_features, *spec.recurrent)
        self.rnns = nn.ModuleList(
            cell(a, b, batch_first=True) for a, b in itertools.pairwise(sizes)
        )
        self.norms = nn.ModuleList(nn.LayerNorm(h) for h in spec.recurrent)
        head: list[nn.Module] = []
        width = spec.recurrent[-1]
        for d in spec.dense:
            head += [nn.Linear(width, d), nn.ReLU()]
            width = d
        head.append(nn.Linear(width, 1))
        self.head = nn.Sequential(*head)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, window, F) -> (B,)."""
        last = len(self.rnns) - 1
        for k, (rnn, norm) in enumerate(zip(self.rnns, self.norms, strict=True)):
            x, _ = rnn(x)
            x = norm(x[:, -1] if k == last else x)
        return self.head(x).squeeze(-1)


def flops_per_prediction(spec: ModelSpec) -> int:
    """Analytic FLOPs of one prediction from one window (convention in the module docstring)."""
    if spec.kind in LINEAR_KINDS:
        return 2 * spec.window * spec.n_features
    gates, pointwise = (4, 9) if spec.kind == "lstm" else (3, 8)
    flops, n_in = 0, spec.n_features
    for k, h in enumerate(spec.recurrent):
        step = 2 * gates * h * (n_in + h) + 2 * gates * h + pointwise * h
        norm_steps = 1 if k == len(spec.recurrent) - 1 else spec.window
        flops += spec.window * step + norm_steps * 7 * h
        n_in = h
    for d in spec.dense:
        flops += 2 * n_in * d + 2 * d
        n_in = d
    return flops + 2 * n_in + 1


class YawModel:
    """A trained regressor: raw windows (n, window, F) -> yaw (n,) [rad]."""

    def __init__(
        self, spec: ModelSpec, standardizer: Standardizer, feature_names: tuple[str, ...] = ()
    ) -> None:
        self.spec = spec
        self.standardizer = standardizer
        self.feature_names = tuple(feature_names)

    def predict(self, windows: np.ndarray) -> np.ndarray:
        """Yaw [rad] for raw (unstandardised) windows of shape (n, window, F)."""
        expected = (self.spec.window, self.spec.n_features)
        if windows.ndim != 3 or windows.shape[1:] != expected:
            raise ValueError(
                f"windows of shape {windows.shape}, expected (n, {expected[0]}, {expected[1]})"
            )
        return self._predict_standardized(self.standardizer.transform(windows))

    def _predict_standardized(self, x: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def weight_tensors(self) -> dict[str, torch.Tensor]:
        """The model's own tensors (without the standardizer), on the CPU."""
        raise NotImplementedError

    def load_weight_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        """Inverse of :meth:`weight_tensors` (shapes already checked)."""
        raise NotImplementedError

    def to(self, device: str | torch.device) -> YawModel:
        """Move to a torch device (no-op for linear models); returns self."""
        return self

    @property
    def n_params(self) -> int:
        """Number of trained parameters."""
        return int(sum(t.numel() for t in self.weight_tensors().values()))

    @property
    def flops(self) -> int:
        """FLOPs per prediction, see :func:`flops_per_prediction`."""
        return flops_per_prediction(self.spec)


class RecurrentYawModel(YawModel):
    """LSTM or GRU regressor."""

    def __init__(
        self, spec: ModelSpec, standardizer: Standardizer, feature_names: tuple[str, ...] = ()
    ) -> None:
        super().__init__(spec, standardizer, feature_names)
        self.net = RecurrentRegressor(spec)
        self.batch_size = 4096

    def _predict_standardized(self, x: np.ndarray) -> np.ndarray:
        device = next(self.net.parameters()).device
        self.net.eval()
        out = []
        with torch.inference_mode():
            for start in range(0, len(x), self.batch_size):
                batch = torch.as_tensor(x[start : start + self.batch_size], device=device)
                out.append(self.net(batch).double().cpu().numpy())
        return np.concatenate(out) if out else np.zeros(0)

    def weight_tensors(self) -> dict[str, torch.Tensor]:
        return {f"net.{k}": v.detach().cpu() for k, v in self.net.state_dict().items()}

    def load_weight_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        self.net.load_state_dict({k.removeprefix("net."): v for k, v in tensors.items()})

    def to(self, device: str | torch.device) -> RecurrentYawModel:
        self.net.to(device)
        return self


class LinearYawModel(YawModel):
    """Ridge or ordinary least squares on the flattened window: y = x . coef + intercept."""

    def __init__(
        self, spec: ModelSpec, standardizer: Standardizer, feature_names: tuple[str, ...] = ()
    ) -> None:
        super().__init__(spec, standardizer, feature_names)
        self.coef = np.zeros(spec.window * spec.n_features)
        self.intercept = 0.0

    def _predict_standardized(self, x: np.ndarray) -> np.ndarray:
        return x.reshape(len(x), -1).astype(np.float64) @ self.coef + self.intercept

    def weight_tensors(self) -> dict[str, torch.Tensor]:
        return {
            "coef": torch.from_numpy(np.asarray(self.coef, dtype=np.float64)),
            "intercept": torch.tensor([self.intercept], dtype=torch.float64),
        }

    def load_weight_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        self.coef = tensors["coef"].double().numpy().copy()
        self.intercept = float(tensors["intercept"][0])


def build_model(
    spec: ModelSpec, standardizer: Standardizer, feature_names: tuple[str, ...] = ()
) -> YawModel:
    """An untrained model of the given architecture."""
    cls = RecurrentYawModel if spec.kind in RECURRENT_KINDS else LinearYawModel
    return cls(spec, standardizer, feature_names)


# --------------------------------------------------------------------------- training


@dataclass(frozen=True)
class TrainConfig:
    """Optimiser settings; defaults are the thesis' hyperparameter table.

    Attributes:
        epochs: training epochs (thesis 400); the best-validation epoch's weights are kept.
        batch_size: windows per Adam step (thesis 128).
        learning_rate: Adam learning rate (thesis 0.00025).
        weight_decay: Adam's L2 penalty on the weights (thesis none: 0).
        input_noise_std: std of Gaussian noise added to the standardised training inputs
            of every batch, in units of each channel's standard deviation (0: none, the
            thesis'); drawn from the fit's seed.
    """

    epochs: int = 400
    batch_size: int = 128
    learning_rate: float = 2.5e-4
    weight_decay: float = 0.0
    input_noise_std: float = 0.0

    def __post_init__(self) -> None:
        if self.input_noise_std < 0 or not math.isfinite(self.input_noise_std):
            raise ValueError(f"input_noise_std must be >= 0, got {self.input_noise_std}")


@dataclass
class TrainHistory:
    """Per-epoch MAE [rad] on the training windows (mean over the epoch's batches) and on
    the validation windows (after the epoch); ``best_epoch`` indexes the kept weights."""

    train_loss: list[float] = field(default_factory=list)
    val_loss: list[float] = field(default_factory=list)
    best_epoch: int = 0
    seconds: float = 0.0


def resolve_device(device: str) -> torch.device:
    """``"cpu"``, ``"cuda"`` / ``"cuda:N"``, or ``"auto"`` (CUDA when available)."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cpu":
        return torch.device("cpu")
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError(f"device {device!r} requested but CUDA is not available")
        return torch.device(device)
    raise ValueError(f"device must be 'cpu', 'cuda' or 'auto', got {device!r}")


def fit_model(
    spec: ModelSpec,
    train: WindowSet,
    val: WindowSet | None = None,
    *,
    config: TrainConfig | None = None,
    device: str = "auto",
    seed: int = 0,
    progress: bool = False,
) -> tuple[YawModel, TrainHistory]:
    """Fit the standardizer on ``train``'s rows, then the model on ``train``'s windows.

    ``val`` selects the best epoch of recurrent models (without it the last epoch is kept)
    and gives the validation curve. Returns the model (on ``device``) and its history.
    """
    if len(train) == 0:
        raise ValueError("fit_model got no training windows")
    if train.window != spec.window or train.n_features != spec.n_features:
        raise ValueError(
            f"windows are {train.window} x {train.n_features}, the spec expects "
            f"{spec.window} x {spec.n_features}"
        )
    start = time.perf_counter()
    torch.manual_seed(seed)  # the initial weights too come from ``seed``, not from earlier fits
    model = build_model(spec, Standardizer.fit_windows(train), train.feature_names)
    if isinstance(model, LinearYawModel):
        history = _fit_linear(model, train, val)
    else:
        assert isinstance(model, RecurrentYawModel)
        history = _fit_recurrent(
            model, train, val, config or TrainConfig(), resolve_device(device), seed, progress
        )
    history.seconds = time.perf_counter() - start
    return model, history


def window_mae(model: YawModel, windows: WindowSet) -> float:
    """MAE [rad] of ``model`` on ``windows``."""
    return float(np.mean(np.abs(model.predict(windows.gather()) - windows.y)))


def _fit_linear(model: LinearYawModel, train: WindowSet, val: WindowSet | None) -> TrainHistory:
    x = model.standardizer.apply(train).flat()
    if model.spec.kind == "ridge":
        regressor: Ridge | LinearRegression = Ridge(alpha=model.spec.ridge_alpha)
    else:
        regressor = LinearRegression()
    regressor.fit(x, train.y)
    model.coef = np.asarray(regressor.coef_, dtype=np.float64).ravel()
    model.intercept = float(regressor.intercept_)
    val_loss = [window_mae(model, val)] if val is not None and len(val) else []
    return TrainHistory(train_loss=[window_mae(model, train)], val_loss=val_loss)


class _DeviceWindows:
    """Standardised windows on a torch device, gathered batch by batch."""

    def __init__(self, windows: WindowSet, samples: torch.Tensor) -> None:
        device = samples.device
        self.samples = samples
        self.end = torch.as_tensor(windows.end_row, device=device)
        self.y = torch.as_tensor(windows.y, dtype=torch.float32, device=device)
        self.offsets = torch.arange(1 - windows.window, 1, device=device)

    def __len__(self) -> int:
        return len(self.end)

    def x(self, index: torch.Tensor | slice) -> torch.Tensor:
        """(B, window, F) inputs of the windows ``index``."""
        return self.samples[self.end[index, None] + self.offsets]


def _train_epoch(
    net: nn.Module,
    data: _DeviceWindows,
    optimizer: torch.optim.Optimizer,
    batch_size: int,
    generator: torch.Generator,
    input_noise_std: float = 0.0,
) -> float:
    """One shuffled pass with the L1 loss; returns the mean batch MAE [rad]."""
    net.train()
    loss_fn = nn.L1Loss()
    order = torch.randperm(len(data), generator=generator).to(data.samples.device)
    total = torch.zeros((), device=data.samples.device)
    for first in range(0, len(order), batch_size):
        idx = order[first : first + batch_size]
        x = data.x(idx)
        if input_noise_std:
            noise = torch.randn(x.shape, generator=generator, dtype=x.dtype)
            x = x + input_noise_std * noise.to(x.device)
        loss = loss_fn(net(x), data.y[idx])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        total += loss.detach() * len(idx)
    return float(total) / len(order)


def _mean_abs_error(net: nn.Module, data: _DeviceWindows, batch_size: int = 4096) -> float:
    net.eval()
    with torch.inference_mode():
        err = sum(
            (net(data.x(slice(i, i + batch_size))) - data.y[i : i + batch_size]).abs().sum()
            for i in range(0, len(data), batch_size)
        )
    return float(err) / len(data)


def _fit_recurrent(
    model: RecurrentYawModel,
    train: WindowSet,
    val: WindowSet | None,
    config: TrainConfig,
    device: torch.device,
    seed: int,
    progress: bool,
) -> TrainHistory:
    generator = torch.Generator().manual_seed(seed)  # batch order; fit_model seeded the weights
    net = model.to(device).net
    with torch.no_grad():
        net.head[-1].bias.fill_(float(train.y.mean()))

    def on_device(samples: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(model.standardizer.transform(samples), device=device)

    samples = on_device(train.samples)
    tr = _DeviceWindows(train, samples)
    va = None
    if val is not None and len(val):
        va = _DeviceWindows(
            val, samples if val.samples is train.samples else on_device(val.samples)
        )
    optimizer = torch.optim.Adam(
        net.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
    )
    history = TrainHistory()
    best_state = None
    epochs = tqdm(range(config.epochs), desc="epochs", leave=False, disable=not progress)
    for epoch in epochs:
        history.train_loss.append(_train_epoch(
            net, tr, optimizer, config.batch_size, generator, config.input_noise_std
        ))
        if va is None:
            history.best_epoch = epoch
            continue
        history.val_loss.append(_mean_abs_error(net, va))
        epochs.set_postfix(train=history.train_loss[-1], val=history.val_loss[-1])
        if history.val_loss[-1] < history.val_loss[history.best_epoch] or best_state is None:
            history.best_epoch = epoch
            best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
    if best_state is not None:
        net.load_state_dict(best_state)
    return history


# --------------------------------------------------------------------------- cost


@dataclass(frozen=True)
class ModelCost:
    """Size and speed of a model: parameters, FLOPs and single-core CPU latency [s]
    per single-window prediction (median over repeats, input standardisation included)."""

    n_params: int
    flops: int
    latency_s: float


def measure_latency_s(model: YawModel, *, repeats: int = 5) -> float:
    """Median wall time [s] of ``model.predict`` on one window, on one CPU thread
    (``torch.set_num_threads(1)`` and a one-thread BLAS), on a CPU copy of the model."""
    cpu_model = copy.deepcopy(model).to("cpu")
    window = np.random.default_rng(0).standard_normal((1, model.spec.window, model.spec.n_features))
    window = window.astype(np.float32)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with threadpool_limits(limits=1):
            timer = timeit.Timer(lambda: cpu_model.predict(window))
            number, _ = timer.autorange()
            times = timer.repeat(repeat=repeats, number=number)
    finally:
        torch.set_num_threads(threads)
    return float(np.median(times) / number)


def model_cost(model: YawModel, *, latency_repeats: int = 5) -> ModelCost:
    """Parameters, FLOPs and latency of a model (``latency_repeats=0`` skips timing: NaN)."""
    latency = measure_latency_s(model, repeats=latency_repeats) if latency_repeats else float("nan")
    return ModelCost(model.n_params, model.flops, latency)


# --------------------------------------------------------------------------- files


def sidecar_path(path: str | os.PathLike[str]) -> Path:
    """The architecture JSON beside a ``.safetensors`` weight file."""
    return Path(path).with_suffix(".json")


def save_model(
    path: str | os.PathLike[str], model: YawModel, extra: dict[str, Any] | None = None
) -> Path:
    """Write ``path`` (safetensors) and its JSON sidecar atomically; returns ``path``.

    ``extra`` (JSON-ready, e.g. training figures) is stored in the sidecar under ``"extra"``.
    """
    path = Path(path)
    if path.suffix != ".safetensors":
        raise ValueError(f"model path {path} must end in .safetensors")
    tensors = dict(model.weight_tensors())
    tensors["standardizer.mean"] = torch.from_numpy(np.asarray(model.standardizer.mean, np.float64))
    tensors["standardizer.std"] = torch.from_numpy(np.asarray(model.standardizer.std, np.float64))
    data = safetensors.torch.save({k: v.contiguous() for k, v in tensors.items()})
    sidecar = {
        "format": MODEL_FORMAT,
        "format_version": MODEL_FORMAT_VERSION,
        "spec": model.spec.to_dict(),
        "feature_names": list(model.feature_names),
        "weights_sha256": sha256_hex(data),
        "extra": extra or {},
    }
    # Two renames: the digest tells load_model when a crash between them left a mixed pair.
    atomic_write(path, lambda f: f.write(data))
    atomic_write(sidecar_path(path), lambda f: f.write(json.dumps(sidecar, indent=2).encode()))
    return path


def stored_alignment(path: str | os.PathLike[str]) -> AlignmentConfig:
    """The alignment a saved model was trained with (its sidecar's ``extra.alignment``);
    the default alignment for a sidecar that does not say."""
    sidecar = sidecar_path(path)
    stored = read_json_mapping(sidecar).get("extra", {}).get("alignment")
    if stored is None:
        return AlignmentConfig()
    try:
        return AlignmentConfig(**stored)
    except TypeError as err:
        raise ValueError(f"{sidecar}: key 'extra.alignment' is not an alignment ({err})") from None


def load_model(path: str | os.PathLike[str]) -> YawModel:
    """Read a model written by :func:`save_model` (onto the CPU).

    Raises ValueError naming the file and the tensor when a tensor is missing, extra or
    of another shape than the sidecar's architecture needs.
    """
    path, sidecar = Path(path), sidecar_path(path)
    if not sidecar.is_file():
        raise ValueError(f"{path}: architecture sidecar {sidecar} not found")
    info = read_json_mapping(sidecar)
    if info.get("format") != MODEL_FORMAT:
        raise ValueError(f"{sidecar}: not a {MODEL_FORMAT} sidecar")
    info = read_json_mapping(sidecar, ("spec", "feature_names"))
    try:
        spec = ModelSpec.from_dict(info["spec"])
        n = spec.n_features
        model = build_model(spec, Standardizer(np.zeros(n), np.ones(n)),
                            tuple(info["feature_names"]))
    except (TypeError, ValueError, KeyError) as err:
        raise ValueError(f"{sidecar}: key 'spec' does not describe a model ({err})") from None
    expected = {k: tuple(v.shape) for k, v in model.weight_tensors().items()}
    expected |= {"standardizer.mean": (n,), "standardizer.std": (n,)}
    if not path.is_file():
        raise ValueError(f"{path}: model weights not found")
    check_weights_digest(path, sidecar, info.get("weights_sha256"))
    try:
        tensors = safetensors.torch.load_file(path)
    except safetensors.SafetensorError as err:
        raise ValueError(f"{path}: not a readable safetensors file ({err})") from None
    for name, shape in expected.items():
        if name not in tensors:
            raise ValueError(f"{path}: tensor '{name}' is missing; {sidecar} expects shape {shape}")
        if tuple(tensors[name].shape) != shape:
            raise ValueError(
                f"{path}: tensor '{name}' has shape {tuple(tensors[name].shape)}, but the "
                f"architecture in {sidecar} expects {shape}"
            )
    extra = sorted(set(tensors) - set(expected))
    if extra:
        raise ValueError(
            f"{path}: unexpected tensor '{extra[0]}' for the architecture in {sidecar}"
        )
    for name, values in tensors.items():
        bad = ~torch.isfinite(values)
        if name == "standardizer.std":
            bad |= values <= 0
        if bool(bad.any()):
            k = int(torch.nonzero(bad.reshape(-1))[0])
            raise ValueError(f"{path}: tensor '{name}' holds {float(values.reshape(-1)[k])!r} "
                             f"at flat index {k}" + (" (a standard deviation must be positive "
                                                     "and finite)" if "std" in name else ""))
    if info["feature_names"] and len(info["feature_names"]) != n:
        raise ValueError(f"{sidecar}: key 'feature_names' names {len(info['feature_names'])} "
                         f"features, the spec has {n}")
    model.standardizer = Standardizer(
        tensors.pop("standardizer.mean").double().numpy(),
        tensors.pop("standardizer.std").double().numpy(),
    )
    model.load_weight_tensors(tensors)
    return model
