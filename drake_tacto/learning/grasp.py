"""PPO on ``drake_tacto/GraspApproach-v0`` (thesis chapter 3): training, checkpoints, curves.

Training (:func:`train`): stable-baselines3 PPO, ``MlpPolicy`` with two hidden layers of 64
(thesis), a rollout of ``n_steps`` = 2048 attempts per policy update in total (thesis:
2048 steps per training iteration), i.e. ``2048 // n_envs`` per environment, over
``n_envs`` SubprocVecEnv workers (one process per core). The rest are SB3's defaults,
spelled out in :class:`TrainConfig`. The training envs draw the camera error wider than the
env's default (:data:`TRAIN_ENV_KWARGS`). Outputs under ``out_dir``:

- ``checkpoints/ppo_<steps>_steps.zip`` every ``checkpoint_every`` attempts, at rollout
  boundaries (with a
  ``.json`` sidecar: training wall time so far); a new run in the same folder resumes from
  the newest one (``resume=True``); a fresh run (``resume=False`` or no checkpoint) first
  moves an earlier run's checkpoints and logs into ``replaced-<k>/``;
- ``episodes.csv``: one row per finished episode (appended, so it survives a resume):
  total steps, worker, reward, attempts, success, reason;
- ``tensorboard/``: SB3's TensorBoard logs plus ``grasp/success_rate`` and
  ``grasp/attempts``;
- ``final_model.zip`` and ``learning_curves.png`` (reward and steps per episode with
  50-episode moving averages, the thesis' figure; redrawn at every checkpoint);
- ``train_summary.json``: wall time, attempts, attempts per second.

Loading (:func:`load_model`) validates the file and the spaces and raises
:class:`CheckpointError` with a readable message otherwise.
"""

from __future__ import annotations

import csv
import io
import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from drake_tacto.io import atomic_write, read_json_mapping, set_aside, write_atomically
from drake_tacto.learning.sb3_io import CheckpointError, load_sb3, save_sb3

__all__ = ["CheckpointError", "TrainConfig", "load_model", "train"]

ENV_ID = "drake_tacto/GraspApproach-v0"

TRAIN_ENV_KWARGS: dict[str, Any] = {"error_std_m": 0.03}
"""Training draws the camera error with σ 0.03 m, wider than the env's and the evaluation's
0.02 m: at 0.02 m the far misses (beyond 2σ) are 5% of the episodes and a policy trained on
them looped there (docs/results-history.md, chapter 3)."""


@dataclass
class TrainConfig:
    """PPO settings (SB3 names; defaults are SB3's unless the thesis says otherwise)."""

    total_timesteps: int = 16384
    """Attempts to train for in total, across workers (8 rollouts of 2048)."""
    n_envs: int = 2
    """SubprocVecEnv workers (one per core); 1 runs in-process (DummyVecEnv)."""
    n_steps: int = 2048
    """Attempts per rollout over all workers (thesis: 2048); per worker n_steps // n_envs."""
    batch_size: int = 64
    n_epochs: int = 10
    learning_rate: float = 1e-3
    """Adam step size (SB3: 3e-4); larger because a run affords only a few rollouts."""
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    net_arch: list[int] = field(default_factory=lambda: [64, 64])
    """Hidden layers of policy and value networks (thesis: 2 x 64)."""
    log_std_init: float = -0.5
    """Initial log standard deviation of the Gaussian policy (SB3: 0). At 0 the first
    attempts spread over ±40 mm, wider than the camera error; −0.5 (σ_a ≈ 0.6) explores
    the contact band without throwing the first attempt away."""
    seed: int = 0
    """Seeds PPO (torch) and the workers' episodes (worker i: seed + i at its first reset)."""
    checkpoint_every: int = 2048
    """Attempts between checkpoints (total over workers), at the start of the first rollout
    after so many: checkpoints fall on rollout boundaries, where a resume continues the run
    exactly (a partial rollout would be thrown away)."""
    env_kwargs: dict[str, Any] = field(default_factory=lambda: dict(TRAIN_ENV_KWARGS))
    """GraspConfig overrides for the training envs (default :data:`TRAIN_ENV_KWARGS`)."""
    device: str = "cpu"

    def per_env_steps(self) -> int:
        """Rollout length of each worker."""
        if self.n_envs < 1 or self.n_steps < self.n_envs:
            raise ValueError(f"need 1 <= n_envs <= n_steps, got {self.n_envs}, {self.n_steps}")
        return self.n_steps // self.n_envs


def make_env(env_kwargs: dict[str, Any] | None = None) -> gym.Env:
    """One monitored grasp env (TimeLimit 50 from the registration)."""
    from stable_baselines3.common.monitor import Monitor

    import drake_tacto.envs  # noqa: F401 (registers the env)

    # No info_keywords: a failed step's info carries only the failure (see DrakeTaskEnv).
    return Monitor(gym.make(ENV_ID, **(env_kwargs or {})))


def make_vec_env(n_envs: int, seed: int, env_kwargs: dict[str, Any] | None = None) -> Any:
    """``n_envs`` grasp envs, worker i seeded ``seed + i`` at its first reset.

    SubprocVecEnv (``spawn``: no forked Drake state) or, for one env, DummyVecEnv.
    """
    from functools import partial

    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    fns = [partial(make_env, env_kwargs) for _ in range(n_envs)]
    env = DummyVecEnv(fns) if n_envs == 1 else SubprocVecEnv(fns, start_method="spawn")
    env.seed(seed)
    return env


def latest_checkpoint(out_dir: Path) -> Path | None:
    """The newest ``checkpoints/ppo_<steps>_steps.zip`` in ``out_dir`` (None if none)."""
    files = list((Path(out_dir) / "checkpoints").glob("ppo_*_steps.zip"))
    if not files:
        return None
    return max(files, key=lambda p: int(p.stem.split("_")[1]))


def load_model(path: str | Path, env: gym.Env | None = None, *, device: str = "cpu") -> Any:
    """Loads an SB3 PPO zip without unpickling (:func:`~drake_tacto.learning.sb3_io.load_sb3`).

    ``env`` (a gymnasium env or a VecEnv) supplies the spaces the file must match; default:
    a fresh grasp task's.

    Raises:
        CheckpointError: missing file, not a valid SB3 zip (corrupt or truncated), not a
            PPO model, or observation/action spaces that differ from the env's.
    """
    from stable_baselines3 import PPO

    if env is None:
        import drake_tacto.envs  # noqa: F401
        from drake_tacto.envs.grasp import GraspApproachTask

        task = GraspApproachTask()
        return load_sb3(PPO, path, observation_space=task.observation_space,
                        action_space=task.action_space, device=device)
    return load_sb3(PPO, path, env, device=device)


def _callbacks(cfg: TrainConfig, out_dir: Path, prior_wall_s: float, t0: float) -> list[Any]:
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm import tqdm

    class Progress(BaseCallback):
        """A tqdm bar over attempts (SB3's own needs ``rich``)."""

        def _on_training_start(self) -> None:
            self.bar = tqdm(total=cfg.total_timesteps, initial=self.model.num_timesteps,
                            unit="attempt", smoothing=0.1)

        def _on_step(self) -> bool:
            self.bar.update(self.model.num_timesteps - self.bar.n)
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    class Episodes(BaseCallback):
        """Appends each finished episode to episodes.csv; logs success and attempts."""

        def _on_training_start(self) -> None:
            self.path = out_dir / "episodes.csv"
            new = not self.path.exists()
            if not new:  # resumed: drop the episodes after the checkpoint, they run again
                with self.path.open(newline="") as f:
                    rows = list(csv.reader(f))
                # A line cut by a crash has too few fields or a partial number: dropped.
                kept = rows[:1] + [r for r in rows[1:] if (n := _episode_row_steps(r)) is not None
                                   and n <= self.model.num_timesteps]
                text = io.StringIO()
                csv.writer(text).writerows(kept)
                write_atomically(self.path, text.getvalue())
            self.file = self.path.open("a", newline="")
            self.writer = csv.writer(self.file)
            if new:
                self.writer.writerow(["timesteps", "worker", "reward", "attempts", "success",
                                      "reason"])
            self.recent: list[tuple[float, float]] = []

        def _on_step(self) -> bool:
            for i, (done, info) in enumerate(zip(self.locals["dones"], self.locals["infos"],
                                                 strict=True)):
                if not done or "episode" not in info:
                    continue
                ep = info["episode"]
                success = bool(info.get("is_success", False))
                reason = info.get("terminal") or info.get("failure") or (
                    "truncated" if info.get("TimeLimit.truncated") else "")
                self.writer.writerow([self.model.num_timesteps, i, round(float(ep["r"]), 4),
                                      int(ep["l"]), int(success), str(reason)[:80]])
                self.recent = (self.recent + [(float(success), float(ep["l"]))])[-50:]
            if self.recent:
                s, n = np.mean(self.recent, axis=0)
                self.logger.record("grasp/success_rate", s)
                self.logger.record("grasp/attempts", n)
            return True

        def _on_rollout_end(self) -> None:
            self.flush()

        def flush(self) -> None:
            self.file.flush()
            os.fsync(self.file.fileno())

        def _on_training_end(self) -> None:
            self.file.close()

    episodes_log = Episodes()

    class Checkpoints(BaseCallback):
        """Saves ``checkpoints/ppo_<steps>_steps.zip`` (atomically) every so often."""

        def _on_training_start(self) -> None:
            self.last = self.model.num_timesteps

        def _on_step(self) -> bool:
            return True

        def _on_rollout_start(self) -> None:
            # At a rollout's start the policy has been trained on every attempt so far, so
            # a resume goes on as the run would have (SB3 keeps no partial rollout).
            if self.model.num_timesteps - self.last >= cfg.checkpoint_every:
                self._save()

        def _on_training_end(self) -> None:
            if self.model.num_timesteps > self.last:
                self._save()

        def _save(self) -> None:
            self.last = self.model.num_timesteps
            episodes_log.flush()  # every episode up to the checkpoint is on disk
            path = save_sb3(self.model, out_dir / "checkpoints" /
                            f"ppo_{self.model.num_timesteps}_steps.zip")
            wall = prior_wall_s + time.perf_counter() - t0  # survives a crash
            write_atomically(path.with_suffix(".json"), json.dumps(
                {"attempts": int(self.model.num_timesteps),
                 "wall_time_total_s": round(wall, 1)}))
            episodes = out_dir / "episodes.csv"
            if episodes.exists():  # curves so far
                plot_learning_curves(episodes, out_dir / "learning_curves.png")

    # Checkpoints before the episode log: its last save flushes the log before it closes.
    return [Progress(), Checkpoints(), episodes_log]


def _episode_row_steps(row: list[str]) -> int | None:
    """The timestep count of a complete episodes.csv row, None for a cut or bad one."""
    if len(row) != 6:
        return None
    try:
        float(row[2]), int(row[3]), int(row[4])
        return int(row[0])
    except (TypeError, ValueError):
        return None


_RESUME_MAY_CHANGE = ("total_timesteps", "checkpoint_every", "device")


def _check_resumed_config(path: Path, cfg: TrainConfig, *, resumed: bool) -> None:
    """A resumed run keeps the settings it started with (the checkpoint carries them);
    only its length, checkpoint period and device may change."""
    if not resumed or not path.is_file():
        return
    stored, now = read_json_mapping(path), json.loads(json.dumps(asdict(cfg)))
    for key in sorted(set(stored) | set(now)):
        if key not in _RESUME_MAY_CHANGE and stored.get(key) != now.get(key):
            raise ValueError(f"{path}: key {key!r} was {stored.get(key)!r} when this run "
                             f"started, now {now.get(key)!r}; resume with the same settings "
                             f"or train into another --out")


def train(cfg: TrainConfig, out_dir: str | Path, *, resume: bool = True) -> dict[str, Any]:
    """Trains (or resumes) PPO on the grasp env; returns the summary (also saved as JSON)."""
    import torch
    from stable_baselines3 import PPO

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)  # a 2 x 64 MLP: threads only compete with the simulators
    checkpoint = latest_checkpoint(out_dir) if resume else None
    if checkpoint is None:  # a fresh run: keep an earlier run's files out of its way
        moved = set_aside(out_dir, ("checkpoints", "episodes.csv", "train_config.json",
                                    "train_summary.json"))
        if moved is not None:
            print(f"an earlier run's checkpoints and logs moved to {moved}")
    # A resumed run draws fresh episodes: offset the worker seeds by the steps done.
    start = 0 if checkpoint is None else int(checkpoint.stem.split("_")[1])
    env = make_vec_env(cfg.n_envs, cfg.seed + start, cfg.env_kwargs)
    try:
        if checkpoint is not None:
            model = load_model(checkpoint, env, device=cfg.device)
            model.set_env(env)
            # Loading re-applies the first run's seed (SB3's _setup_model): re-seed torch,
            # the action space and the workers with the offset seed.
            model.set_random_seed(cfg.seed + start)
            env.seed(cfg.seed + start)
            print(f"resuming from {checkpoint} ({model.num_timesteps} attempts done)")
        else:
            model = PPO(
                "MlpPolicy", env, n_steps=cfg.per_env_steps(), batch_size=cfg.batch_size,
                n_epochs=cfg.n_epochs, learning_rate=cfg.learning_rate, gamma=cfg.gamma,
                gae_lambda=cfg.gae_lambda, clip_range=cfg.clip_range, ent_coef=cfg.ent_coef,
                vf_coef=cfg.vf_coef, max_grad_norm=cfg.max_grad_norm, seed=cfg.seed,
                policy_kwargs={"net_arch": list(cfg.net_arch),
                               "log_std_init": cfg.log_std_init},
                tensorboard_log=str(out_dir / "tensorboard"), device=cfg.device, verbose=0)
            env.seed(cfg.seed)  # PPO(seed=...) seeds too; explicit for the record
        _check_resumed_config(out_dir / "train_config.json", cfg, resumed=checkpoint is not None)
        write_atomically(out_dir / "train_config.json", json.dumps(asdict(cfg), indent=2))
        remaining = cfg.total_timesteps - model.num_timesteps
        t0, steps0 = time.perf_counter(), model.num_timesteps
        prior_wall = _prior_wall_time(checkpoint)
        if remaining > 0:
            model.learn(remaining, callback=_callbacks(cfg, out_dir, prior_wall, t0),
                        reset_num_timesteps=False, tb_log_name="ppo")
        wall = time.perf_counter() - t0
        save_sb3(model, out_dir / "final_model.zip")
    finally:
        env.close()
    done = model.num_timesteps - steps0
    summary = {"attempts": int(model.num_timesteps), "attempts_this_run": int(done),
               "wall_time_s": round(wall, 1),
               "attempts_per_s": round(done / wall, 3) if wall > 0 else None,
               "n_envs": cfg.n_envs, "resumed_from": str(checkpoint) if checkpoint else None}
    summary["wall_time_total_s"] = round(prior_wall + wall, 1)
    write_atomically(out_dir / "train_summary.json", json.dumps(summary, indent=2))
    if (out_dir / "episodes.csv").exists():
        plot_learning_curves(out_dir / "episodes.csv", out_dir / "learning_curves.png")
    return summary


def _prior_wall_time(checkpoint: Path | None) -> float:
    """Training wall time [s] up to ``checkpoint`` (its JSON sidecar; 0 if none)."""
    if checkpoint is None or not checkpoint.with_suffix(".json").exists():
        return 0.0
    return float(json.loads(checkpoint.with_suffix(".json").read_text())["wall_time_total_s"])


def moving_average(values: np.ndarray, window: int = 50) -> np.ndarray:
    """Trailing mean over up to ``window`` values (the first ones use what exists)."""
    values = np.asarray(values, dtype=float)
    c = np.cumsum(np.r_[0.0, values])
    n = np.minimum(np.arange(1, len(values) + 1), window)
    return (c[1:] - c[np.arange(1, len(values) + 1) - n]) / n


def plot_learning_curves(episodes_csv: str | Path, out: str | Path, window: int = 50) -> Path:
    """Reward and attempts per episode with ``window``-episode moving averages (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with Path(episodes_csv).open(newline="") as f:  # a running job may have cut its last line
        rows = [r for r in csv.DictReader(f) if _episode_row_steps(list(r.values())) is not None]
    reward = np.array([float(r["reward"]) for r in rows])
    steps = np.array([float(r["attempts"]) for r in rows])
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for ax, y, name in ((axes[0], reward, "reward per episode"),
                        (axes[1], steps, "attempts per episode")):
        x = np.arange(1, len(y) + 1)
        ax.plot(x, y, ".", ms=3, alpha=0.4, label=name)
        if len(y):
            ax.plot(x, moving_average(y, window), "-", lw=2, label=f"{window}-episode mean")
        ax.set_ylabel(name.split(" per")[0])
        ax.legend(loc="best")
        ax.grid(alpha=0.3)
    axes[1].set_xlabel("episode")
    fig.suptitle("PPO grasp approach under positional uncertainty")
    fig.tight_layout()
    out = atomic_write(out, lambda f: fig.savefig(f, format=Path(out).suffix[1:] or "png",
                                                dpi=120))
    plt.close(fig)
    return out
