"""Pretraining on demonstrations and the DQN initialised from it (thesis chapter 4).

Network: dense 64 → 32 → 16 (ReLU) and a softmax layer over the 8 actions, trained with
cross-entropy on the one-hot demonstration actions (features: the env observation of each
recorded step). The layers are built with stable-baselines3's ``create_mlp``, exactly as the
DQN's Q-network, so that the Q-network starts as a copy: its Q-values are the pretrained
logits (the inputs of the softmax), and its greedy action is the pretrained network's most
probable action.

Weights are stored as safetensors (no pickle) next to a JSON file with the settings and the
loss history.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from stable_baselines3.common.torch_layers import create_mlp

from drake_tacto.envs.extract import OBS_SIZE
from drake_tacto.io import write_atomically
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


def pretrain(demos: list[Demonstration], config: PretrainConfig | None = None) -> PretrainResult:
    """Train the network on ``demos`` (cross-entropy on one-hot actions, Adam)."""
    config = config or PretrainConfig()
    X, y = dataset(demos)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a 15-64-32-16-8 network is fastest on one thread
    try:
        return _train(X, y, config, sorted({d.peg for d in demos}))
    finally:
        torch.set_num_threads(threads)


def _train(X: np.ndarray, y: np.ndarray, config: PretrainConfig, pegs: list[str]
           ) -> PretrainResult:
    gen = torch.Generator().manual_seed(int(config.seed))
    torch.manual_seed(int(config.seed))
    net = PretrainNet()
    opt = torch.optim.Adam(net.parameters(), lr=config.learning_rate)
    Xt, yt = torch.from_numpy(X), torch.from_numpy(y)
    onehot = torch.nn.functional.one_hot(yt, len(ACTIONS)).float()
    losses = []
    for _ in range(int(config.epochs)):
        perm = torch.randperm(len(Xt), generator=gen)
        total = 0.0
        for i in range(0, len(Xt), config.batch_size):
            idx = perm[i:i + config.batch_size]
            loss = torch.nn.functional.cross_entropy(net(Xt[idx]), onehot[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        losses.append(total / len(Xt))
    with torch.no_grad():
        acc = float((net(Xt).argmax(dim=1) == yt).float().mean())
    return PretrainResult(net, losses, acc, len(X), pegs)


def save_pretrained(result: PretrainResult, path: str | Path) -> Path:
    """Write ``<path>.safetensors`` and ``<path>.json`` atomically; returns the weights path."""
    path = Path(path).with_suffix(".safetensors")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    save_file({k: v.contiguous() for k, v in result.net.state_dict().items()}, str(tmp))
    tmp.replace(path)
    meta = {"obs_size": result.net.obs_size, "n_actions": result.net.n_actions,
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
    meta = json.loads(path.with_suffix(".json").read_text())
    if meta.get("actions") != list(ACTIONS):
        raise ValueError(f"{path}: key 'actions' is {meta.get('actions')}, this version uses "
                         f"{list(ACTIONS)}")
    net = PretrainNet(meta["obs_size"], meta["n_actions"], tuple(meta["net_arch"]))
    net.load_state_dict(load_file(str(path)))
    return net


# --------------------------------------------------------------------------- DQN
@dataclass
class DQNSettings:
    """The thesis' DQN settings (stable-baselines3 names)."""

    batch_size: int = 32
    train_freq: int = 4
    target_update_interval: int = 8
    gamma: float = 0.75
    learning_rate: float = 1e-3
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


def config_dict(obj: Any) -> dict[str, Any]:
    """A dataclass as a JSON-ready dict."""
    return asdict(obj)
