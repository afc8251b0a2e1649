"""Evaluation of grasp-approach policies against baselines, and the deployed-policy replay.

Methods (each maps the env's observation to an action in [-1, 1]; a baseline may keep a
memory of its own actions within an episode, never the object's pose):

- ``ppo``: the trained policy, ``model.predict(obs, deterministic=True)``.
- ``camera``: the camera estimate alone, a = 0 every attempt (no search).
- ``random``: random search: each attempt a target drawn uniformly within ±2σ of the
  estimate (σ = the env's ``error_std_m``), reached through the action (clipped).
- ``scripted``: tactile search: step ``scripted_step_m`` (0.02 m, the width of the
  direct-grasp window) toward the side whose module was pressed (barometer above
  threshold or tilted); without a side (a jaw on the cuboid, or nothing touched) a
  zig-zag about the estimate with growing amplitude (+1, −1, +2, −2, ... steps).

Metrics per method over the same held-out seeds: success rate within the 50-attempt limit,
mean attempts of the successful episodes, mean attempts of all episodes (a failure counts
its attempts, up to 50).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from drake_tacto.envs.grasp import GraspConfig
from drake_tacto.io import write_atomically

METHODS = ("ppo", "camera", "random", "scripted")


class CameraOnly:
    """The estimate alone: never corrects (a = 0)."""

    def reset(self, seed: int, config: GraspConfig, first_obs: np.ndarray) -> None:
        """Nothing to remember."""

    def act(self, obs: np.ndarray) -> float:
        """Always 0."""
        return 0.0


class RandomSearch:
    """Each attempt a target uniformly within ±2σ of the estimate."""

    def reset(self, seed: int, config: GraspConfig, first_obs: np.ndarray) -> None:
        """Seeds its generator; offsets count from the estimate (the first attempt already
        goes to a random one)."""
        self.rng = np.random.default_rng([seed, 0x5EA])
        self.config, self.offset_m = config, 0.0

    def act(self, obs: np.ndarray) -> float:
        """The action that moves the target to a fresh random offset (clipped)."""
        c = self.config
        target = self.rng.uniform(-2.0, 2.0) * c.error_std_m
        a = float(np.clip((target - self.offset_m) / c.step_m, -1.0, 1.0))
        self.offset_m += a * c.step_m
        return a


class ScriptedTactile:
    """Step toward the pressed module's side; zig-zag when no side is known."""

    def __init__(self, scripted_step_m: float = 0.02) -> None:
        """``scripted_step_m``: the correction per attempt toward a pressed side [m]."""
        self.scripted_step_m = scripted_step_m

    def reset(self, seed: int, config: GraspConfig, first_obs: np.ndarray) -> None:
        """Starts at the estimate."""
        self.config, self.offset_m, self.zigzag, self.first = config, 0.0, 0, True

    def act(self, obs: np.ndarray) -> float:
        """+y for the left module (it sits on the +y jaw), −y for the right one."""
        c = self.config
        pressed = [obs[4 + m] > 1.0 + c.pressure_rise
                   or np.linalg.norm(obs[6 + 3 * m:9 + 3 * m]) > c.collision_tilt_rad
                   for m in range(2)]
        if pressed[0] != pressed[1]:
            target = self.offset_m + (self.scripted_step_m if pressed[0] else
                                      -self.scripted_step_m)
        elif self.first:
            target = 0.0
        else:
            self.zigzag += 1
            k = (self.zigzag + 1) // 2
            target = (k if self.zigzag % 2 else -k) * self.scripted_step_m
        self.first = False
        a = float(np.clip((target - self.offset_m) / c.step_m, -1.0, 1.0))
        self.offset_m += a * c.step_m
        return a


class PPOPolicy:
    """A loaded SB3 model, deterministic."""

    def __init__(self, model: Any) -> None:
        """``model``: from :func:`drake_tacto.learning.grasp.load_model`."""
        self.model = model

    def reset(self, seed: int, config: GraspConfig, first_obs: np.ndarray) -> None:
        """Stateless (an MLP)."""

    def act(self, obs: np.ndarray) -> float:
        """``model.predict(obs, deterministic=True)``."""
        return float(self.model.predict(obs, deterministic=True)[0][0])


def run_episode(env: Any, policy: Any, seed: int) -> dict[str, Any]:
    """One episode with ``seed``; returns success, attempts, reward, end reason, error."""
    obs, info = env.reset(seed=seed)
    config = env.unwrapped.task.config
    policy.reset(seed, config, obs)
    total, attempts = 0.0, 0
    while True:
        obs, reward, terminated, truncated, info = env.step(
            np.array([policy.act(obs)], dtype=np.float32))
        total += reward
        attempts += 1
        if terminated or truncated:
            break
    reason = info.get("terminal") or info.get("failure") or "step_limit"
    return {"seed": seed, "success": bool(info.get("is_success", False)),
            "attempts": attempts, "reward": round(total, 4), "reason": str(reason),
            "error_m": round(float(info.get("error_m", np.nan)), 5)}


_WORKER: dict[str, Any] = {}


def _init_worker(model_path: str | None, env_kwargs: dict[str, Any]) -> None:
    import gymnasium as gym
    import torch

    import drake_tacto.envs  # noqa: F401

    torch.set_num_threads(1)
    _WORKER["env"] = gym.make("drake_tacto/GraspApproach-v0", **env_kwargs)
    _WORKER["policies"] = {"camera": CameraOnly(), "random": RandomSearch(),
                           "scripted": ScriptedTactile()}
    if model_path is not None:
        from drake_tacto.learning.grasp import load_model

        _WORKER["policies"]["ppo"] = PPOPolicy(load_model(model_path, _WORKER["env"]))


def _run_job(job: tuple[str, int]) -> dict[str, Any]:
    method, seed = job
    record = run_episode(_WORKER["env"], _WORKER["policies"][method], seed)
    record["method"] = method
    return record


def evaluate(methods: list[str], seeds: list[int], *, model_path: str | Path | None = None,
             workers: int = 2, env_kwargs: dict[str, Any] | None = None,
             ) -> dict[str, list[dict[str, Any]]]:
    """Every method on every seed (same seeds: paired comparison); episode records."""
    unknown = set(methods) - set(METHODS)
    if unknown:
        raise ValueError(f"unknown methods {sorted(unknown)}; choose from {METHODS}")
    path = None if model_path is None else str(model_path)
    if "ppo" in methods:
        from drake_tacto.learning.grasp import load_model

        load_model(path)  # fail fast, in this process, with the checkpoint's error
    jobs = [(m, s) for m in methods for s in seeds]
    kwargs = dict(env_kwargs or {})
    if workers <= 1:
        _init_worker(path, kwargs)
        records = [_run_job(j) for j in jobs]
    else:
        with ProcessPoolExecutor(workers, mp_context=get_context("spawn"),
                                 initializer=_init_worker, initargs=(path, kwargs)) as pool:
            records = list(pool.map(_run_job, jobs))
    return {m: [r for r in records if r["method"] == m] for m in methods}


def summarize(records: list[dict[str, Any]]) -> dict[str, float]:
    """Success rate, mean attempts of successes and of all episodes."""
    success = np.array([r["success"] for r in records], dtype=bool)
    attempts = np.array([r["attempts"] for r in records], dtype=float)
    return {"episodes": len(records), "success_rate": float(success.mean()),
            "attempts_success": float(attempts[success].mean()) if success.any() else np.nan,
            "attempts_all": float(attempts.mean())}


def write_report(results: dict[str, list[dict[str, Any]]], out: str | Path,
                 title: str = "", env_kwargs: dict[str, Any] | None = None) -> str:
    """A markdown table (to ``out``) and, in ``out`` with .json, the episode records with
    the environment settings that made them (``{"env_kwargs": ..., "results": ...}``)."""
    lines = [f"# Grasp approach evaluation{': ' + title if title else ''}", "",
             "| method | success rate | mean attempts (successes) | mean attempts (all) |",
             "|---|---|---|---|"]
    for method, records in results.items():
        s = summarize(records)
        lines.append(f"| {method} | {100 * s['success_rate']:.0f}% | "
                     f"{s['attempts_success']:.2f} | {s['attempts_all']:.2f} |")
    table = "\n".join(lines) + "\n"
    out = Path(out)
    write_atomically(out, table)
    write_atomically(out.with_suffix(".json"), json.dumps(
        {"env_kwargs": env_kwargs or {}, "results": results}, indent=1))
    return table


def replay(model_path: str | Path, out_dir: str | Path, *, episodes: int = 3,
           seed: int = 200000, env_kwargs: dict[str, Any] | None = None,
           max_attempts: int = 10) -> Iterator[tuple[Path, dict[str, Any]]]:
    """The trained policy inside the Diagram (``LearnedPolicySystem``), one HTML per episode.

    The policy system evaluates the SB3 network at t = k T (T = one attempt) on the
    sequencer's observation; the environment's judge (true object state) only decides when
    an episode ends. Yields (HTML path, episode record).
    """
    from pydrake.geometry import Meshcat
    from pydrake.systems.analysis import Simulator

    from drake_tacto.envs.grasp import build_grasp_diagram, run_attempt, start_episode
    from drake_tacto.learning.grasp import load_model
    from drake_tacto.systems.policy import LearnedPolicySystem

    config = replace(GraspConfig(), **(env_kwargs or {}))
    model = load_model(model_path)
    out_dir = Path(out_dir)
    meshcat = Meshcat()
    for k in range(episodes):
        policy = LearnedPolicySystem.from_sb3(model, update_period_s=config.attempt_s)
        systems = build_grasp_diagram(config, meshcat=meshcat, policy=policy)
        simulator = Simulator(systems.diagram)
        context = simulator.get_mutable_context()
        draws = start_episode(systems, context, config, np.random.default_rng(seed + k))
        meshcat.Delete()
        meshcat.StartRecording(frames_per_second=30.0, set_visualizations_while_recording=False)
        simulator.Initialize()
        record: dict[str, Any] = {"error_m": round(draws["error_m"], 4), "outcomes": []}
        for attempt in range(max_attempts):
            _, judged = run_attempt(systems, simulator, config, attempt, draws["z0_m"])
            record["outcomes"].append(judged["outcome"])
            if judged["terminal"] is not None:
                break
        meshcat.StopRecording()
        meshcat.PublishRecording()
        path = write_atomically(out_dir / f"episode_{k}.html", meshcat.StaticHtml())
        os.chmod(path, 0o644)
        record["success"] = record["outcomes"][-1] == "success"
        yield path, record
