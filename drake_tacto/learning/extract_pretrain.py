"""Pretraining on demonstrations and the DQN initialised from it (thesis chapter 4).

Network: dense 64 → 32 → 16 (ReLU) and a softmax layer over the 8 actions, trained with
cross-entropy on the one-hot demonstration actions (features: the env observation of each
recorded step).

Two things make the tactile part of the observation usable (``PretrainConfig``):

- ``standardize``: the features are trained standardised (mean 0, std 1 over the training
  steps; a std below ``min_std`` counts as ``min_std``), and the scaling is then folded into
  the first layer's weights and bias, so the network still reads the raw observation and the
  DQN's Q-network is the same architecture. Raw, the pressures (std 0.01) and ΔQ (std
  0.0002–0.02) were invisible next to the positions (std 1 cm): the all-pegs network then
  could not tell a slanted peg jamming from a curved one rising and pulled every slanted
  peg with the curved moves (z+, pitch−) until it slipped out of the grip.
- ``balance_pegs``: each peg's steps weigh the same in the loss in total (the vertical peg
  has 3 demonstrations of 13–15 steps, the others 12 of 18–35).

The softmax does not fix the logits' common offset; ``center_logits`` shifts the last bias so
that the largest logit averages 0 over the training steps (the probabilities, hence the
network's choices, do not change). The Q-network starts from these logits, so the offset is
the Q-value the DQN first believes in: left at the ≈ +3.5 that training happened to give, every
TD update pulls the chosen action's value toward r + γ·max Q, a drift of about
0.1 − 0.25 · 3.5 per step whatever the move did, against a median gap of 1–1.6 to the second
logit. Centred, the first TD errors are about the rewards themselves (+0.1 rising, −0.5
rubbing or losing the peg). Measured on the slanted peg pretrained on all pegs it changed
nothing (3, 4, 4 episodes to the first success on seeds 0–2 with and without it at the DQN's
1e-4; at 1e-3 it did not prevent the collapse that the learning rate caused, see
``DQNSettings.learning_rate``); it only removes an arbitrary offset from the Q-values.

The layers are built with stable-baselines3's ``create_mlp``, exactly as the DQN's Q-network,
so that the Q-network starts as a copy: its Q-values are the pretrained logits (the inputs of
the softmax), and its greedy action is the pretrained network's most probable action.

Weights are stored as safetensors (no pickle) next to a JSON file with the settings and the
loss history.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save
from stable_baselines3.common.torch_layers import create_mlp

from drake_tacto.envs.extract import OBS_SIZE
from drake_tacto.io import check_weights_digest, read_json_mapping, sha256_hex, write_atomically
from drake_tacto.learning.extract_demos import Demonstration
from drake_tacto.learning.extract_motion import ACTIONS

NET_ARCH: tuple[int, ...] = (64, 32, 16)
"""Hidden layer widths (the thesis' three dense layers)."""


class PretrainNet(torch.nn.Module):
    """Dense 64-32-16 network; ``forward`` gives logits, ``proba`` the softmax."""

    def __init__(self, obs_size: int = OBS_SIZE, n_actions: int = len(ACTIONS),
                 net_arch: tuple[int, ...] = NET_ARCH) -> None:
        super().__init__()
        self.obs_size, self.n_actions, self.net_arch = obs_size, n_actions, tuple(net_arch)
        self.q_net = torch.nn.Sequential(*create_mlp(obs_size, n_actions, list(net_arch)))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Logits (batch, n_actions)."""
        return self.q_net(obs)

    def proba(self, obs: torch.Tensor) -> torch.Tensor:
        """Action probabilities (the softmax layer)."""
        return torch.softmax(self.forward(obs), dim=-1)


@dataclass
class PretrainConfig:
    """Training settings."""

    epochs: int = 200
    batch_size: int = 64
    learning_rate: float = 1e-3
    seed: int = 0
    standardize: bool = True
    """Train on standardised features and fold the scaling into the first layer."""
    min_std: float = 0.005
    """Floor of a feature's std in the standardisation (ΔQ's w varies by 2e-4)."""
    balance_pegs: bool = True
    """Weight each step by 1 / (its peg's steps) so that every peg weighs the same."""


@dataclass
class PretrainResult:
    """The trained network and what happened."""

    net: PretrainNet
    losses: list[float] = field(default_factory=list)
    """Mean cross-entropy per epoch."""
    accuracy: float = 0.0
    """Fraction of demonstration steps whose action is the network's most probable one."""
    n_samples: int = 0
    pegs: list[str] = field(default_factory=list)


def dataset(demos: list[Demonstration]) -> tuple[np.ndarray, np.ndarray]:
    """Features (N, 15) float32 and action indices (N,) of all steps of ``demos``."""
    if not demos:
        raise ValueError("pretraining needs at least one demonstration")
    X = np.concatenate([d.observation for d in demos]).astype(np.float32)
    y = np.concatenate([d.action_indices() for d in demos])
    return X, y


def peg_weights(demos: list[Demonstration]) -> np.ndarray:
    """Per-step loss weights (N,), mean 1, that give every peg of ``demos`` the same total."""
    pegs = np.concatenate([[d.peg] * d.n_steps for d in demos])
    w = np.empty(len(pegs))
    for p in set(pegs.tolist()):
        mask = pegs == p
        w[mask] = len(pegs) / (len(set(pegs.tolist())) * mask.sum())
    return w.astype(np.float32)


def pretrain(demos: list[Demonstration], config: PretrainConfig | None = None) -> PretrainResult:
    """Train the network on ``demos`` (cross-entropy on one-hot actions, Adam)."""
    config = config or PretrainConfig()
    X, y = dataset(demos)
    w = peg_weights(demos) if config.balance_pegs else np.ones(len(y), dtype=np.float32)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a 15-64-32-16-8 network is fastest on one thread
    try:
        return _train(X, y, w, config, sorted({d.peg for d in demos}))
    finally:
        torch.set_num_threads(threads)


def _train(X: np.ndarray, y: np.ndarray, w: np.ndarray, config: PretrainConfig,
           pegs: list[str]) -> PretrainResult:
    gen = torch.Generator().manual_seed(int(config.seed))
    torch.manual_seed(int(config.seed))
    net = PretrainNet()
    opt = torch.optim.Adam(net.parameters(), lr=config.learning_rate)
    if config.standardize:
        mu = X.mean(axis=0)
        sd = np.maximum(X.std(axis=0), config.min_std)
    else:
        mu, sd = np.zeros(X.shape[1], np.float32), np.ones(X.shape[1], np.float32)
    Xt, yt = torch.from_numpy((X - mu) / sd).float(), torch.from_numpy(y)
    wt = torch.from_numpy(w)
    losses = []
    for _ in range(int(config.epochs)):
        perm = torch.randperm(len(Xt), generator=gen)
        total = 0.0
        for i in range(0, len(Xt), config.batch_size):
            idx = perm[i:i + config.batch_size]
            ce = torch.nn.functional.cross_entropy(net(Xt[idx]), yt[idx], reduction="none")
            loss = (ce * wt[idx]).sum() / wt[idx].sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float((ce * wt[idx]).sum().detach())
        losses.append(total / float(wt.sum()))
    fold_standardization(net, mu, sd)
    center_logits(net, X)
    with torch.no_grad():
        acc = float((net(torch.from_numpy(X)).argmax(dim=1) == yt).float().mean())
    return PretrainResult(net, losses, acc, len(X), pegs)


def center_logits(net: PretrainNet, X: np.ndarray) -> None:
    """Shift the last layer's bias so that the largest logit averages 0 over ``X`` (in place)."""
    with torch.no_grad():
        offset = net(torch.from_numpy(np.asarray(X, dtype=np.float32))).max(dim=1).values.mean()
        net.q_net[-1].bias -= offset


def fold_standardization(net: PretrainNet, mean: np.ndarray, std: np.ndarray) -> None:
    """Make ``net`` read raw features: first layer W x + b on (x − mean)/std, in place."""
    first = net.q_net[0]
    with torch.no_grad():
        W = first.weight / torch.as_tensor(std, dtype=first.weight.dtype)
        first.bias -= W @ torch.as_tensor(mean, dtype=first.weight.dtype)
        first.weight.copy_(W)


def save_pretrained(result: PretrainResult, path: str | Path) -> Path:
    """Write ``<path>.safetensors`` and ``<path>.json`` atomically; returns the weights path."""
    path = Path(path).with_suffix(".safetensors")
    path.parent.mkdir(parents=True, exist_ok=True)
    data = save({k: v.contiguous() for k, v in result.net.state_dict().items()})
    write_atomically(path, data)
    meta = {"obs_size": result.net.obs_size, "n_actions": result.net.n_actions,
            "weights_sha256": sha256_hex(data),
            "net_arch": list(result.net.net_arch), "actions": list(ACTIONS),
            "losses": result.losses, "accuracy": result.accuracy,
            "n_samples": result.n_samples, "pegs": result.pegs}
    write_atomically(path.with_suffix(".json"), json.dumps(meta, indent=1))
    return path


def load_pretrained(path: str | Path) -> PretrainNet:
    """Read a network written by :func:`save_pretrained`."""
    path = Path(path).with_suffix(".safetensors")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: pretrained network not found")
    sidecar = path.with_suffix(".json")
    if not sidecar.is_file():
        raise FileNotFoundError(f"{path}: architecture sidecar {sidecar} not found")
    meta = read_json_mapping(sidecar)
    if meta.get("actions") != list(ACTIONS):
        raise ValueError(f"{path}: key 'actions' is {meta.get('actions')}, this version uses "
                         f"{list(ACTIONS)}")
    meta = read_json_mapping(sidecar, ("obs_size", "n_actions", "net_arch"))
    net = PretrainNet(meta["obs_size"], meta["n_actions"], tuple(meta["net_arch"]))
    check_weights_digest(path, sidecar, meta.get("weights_sha256"))
    try:
        net.load_state_dict(load_file(str(path)))
    except (RuntimeError, OSError, SafetensorError) as err:
        raise ValueError(f"{path}: weights do not fit the sidecar's architecture "
                         f"{meta['net_arch']} ({err})") from None
    return net


# --------------------------------------------------------------------------- DQN
@dataclass
class DQNSettings:
    """The thesis' DQN settings (stable-baselines3 names)."""

    batch_size: int = 32
    train_freq: int = 4
    target_update_interval: int = 8
    gamma: float = 0.75
    learning_rate: float = 1e-4
    """Adam step (the thesis gives none; SB3's DQN default). At 1e-3 the first 25 updates,
    made mostly on the random moves of the ε ramp, replaced a pretrained network's pulls by
    other moves before its first greedy episode was over."""
    learning_starts: int = 32
    buffer_size: int = 20_000
    exploration_steps_scratch: int = 200
    """Steps over which ε anneals from 1 without pretraining (the thesis' 200)."""
    exploration_steps_pretrained: int = 50
    """… and with a pretrained Q-network (the thesis' 50)."""
    exploration_final_eps: float = 0.05


def make_dqn(env: Any, *, pretrained: PretrainNet | None, total_timesteps: int, seed: int,
             settings: DQNSettings | None = None, tensorboard_log: str | None = None) -> Any:
    """An SB3 DQN with the 64-32-16 Q-network, initialised from ``pretrained`` if given.

    ε anneals linearly from 1 to ``exploration_final_eps`` over the thesis' 200 steps (no
    pretraining) or 50 steps (pretrained), expressed as SB3's ``exploration_fraction`` of
    ``total_timesteps``.
    """
    from stable_baselines3 import DQN

    s = settings or DQNSettings()
    steps = s.exploration_steps_pretrained if pretrained is not None else \
        s.exploration_steps_scratch
    model = DQN(
        "MlpPolicy", env, learning_rate=s.learning_rate, buffer_size=s.buffer_size,
        learning_starts=s.learning_starts, batch_size=s.batch_size, gamma=s.gamma,
        train_freq=s.train_freq, gradient_steps=1, target_update_interval=s.target_update_interval,
        exploration_fraction=min(1.0, steps / max(1, total_timesteps)),
        exploration_initial_eps=1.0, exploration_final_eps=s.exploration_final_eps,
        policy_kwargs={"net_arch": list(NET_ARCH)}, seed=int(seed), verbose=0,
        tensorboard_log=tensorboard_log, device="cpu")
    if pretrained is not None:
        init_q_network(model, pretrained)
    return model


def init_q_network(model: Any, pretrained: PretrainNet) -> None:
    """Copy the pretrained weights into the DQN's Q-network and its target network."""
    state = pretrained.q_net.state_dict()
    model.policy.q_net.q_net.load_state_dict(state)
    model.policy.q_net_target.q_net.load_state_dict(state)
