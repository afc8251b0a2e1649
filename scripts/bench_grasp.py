"""Grasp-approach throughput → the ``grasp`` section of BENCHMARKS.md.

Attempts per second (one env step = one grasp attempt, 0.85 s simulated) with random
actions: one process, and ``--workers`` SubprocVecEnv workers; plus the wall time of the
training run in ``--run`` (its train_summary.json), if there is one. Only the text between
``<!-- grasp:begin -->`` and ``<!-- grasp:end -->`` is replaced (atomically).

    python scripts/bench_grasp.py [--attempts 40] [--workers 2] [--run runs/grasp]
"""

import argparse
import fcntl
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from drake_tacto.bench import replace_section
from drake_tacto.envs.grasp import DEFAULT_SCENE
from drake_tacto.learning.grasp import make_env, make_vec_env
from drake_tacto.scene import load_scenario


def attempts_per_s_single(n_attempts: int, seed: int = 0) -> float:
    """One env in this process; build and the first reset excluded."""
    env = make_env()
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    start = time.perf_counter()
    for _ in range(n_attempts):
        _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 1).astype(np.float32))
        if terminated or truncated:
            env.reset()
    wall = time.perf_counter() - start
    env.close()
    return n_attempts / wall


def attempts_per_s_vec(n_envs: int, n_attempts: int, seed: int = 0) -> float:
    """``n_envs`` SubprocVecEnv workers; total attempts over all workers per second."""
    env = make_vec_env(n_envs, seed)
    rng = np.random.default_rng(seed)
    env.reset()
    steps = max(1, n_attempts // n_envs)
    start = time.perf_counter()
    for _ in range(steps):
        env.step(rng.uniform(-1, 1, (n_envs, 1)).astype(np.float32))
    wall = time.perf_counter() - start
    env.close()
    return steps * n_envs / wall


def training_line(run: Path) -> str:
    summary = run / "train_summary.json"
    if not summary.exists():
        return f"Training: no run in `{run}` yet."
    s = json.loads(summary.read_text())
    cfg = json.loads((run / "train_config.json").read_text()) if (
        run / "train_config.json").exists() else {}
    resumed = " (resumed; total over its sessions)" if s.get("resumed_from") else ""
    return (f"Full training run (`drake-tacto grasp train --out {run}`, {s['n_envs']} "
            f"SubprocVecEnv workers, n_steps {cfg.get('n_steps')}, lr "
            f"{cfg.get('learning_rate')}, seed {cfg.get('seed')}, training env "
            f"{cfg.get('env_kwargs')}): {s['attempts']} attempts in "
            f"{s['wall_time_total_s'] / 60:.1f} min wall time{resumed}, "
            f"{s.get('attempts_per_s')} attempts/s on average. Slower than the random-action "
            f"rate above once the policy grasps: contact attempts cost more.")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--attempts", type=int, default=40)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--run", type=Path, default=Path("runs/grasp"))
    parser.add_argument("--out", type=Path, default=Path("BENCHMARKS.md"))
    args = parser.parse_args()
    load0 = os.getloadavg()[0]
    time_step_ms = 1e3 * load_scenario(DEFAULT_SCENE).time_step_s
    single = attempts_per_s_single(args.attempts)
    vec = attempts_per_s_vec(args.workers, args.attempts)
    load1 = os.getloadavg()[0]
    body = "\n".join([
        "## Grasp approach (`python scripts/bench_grasp.py`)",
        "",
        f"One env step = one grasp attempt (0.85 s simulated, {time_step_ms:g} ms plant step, all sensors "
        f"and Madgwick filters), random actions, {args.attempts} attempts per configuration; "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores shared with "
        f"other jobs (1-min load average {load0:.1f} before, {load1:.1f} after), "
        f"{time.strftime('%Y-%m-%d')}.",
        "",
        "| configuration | attempts/s | simulated s per wall s |",
        "|---|---|---|",
        f"| 1 process | {single:.2f} | {0.85 * single:.2f} |",
        f"| {args.workers} SubprocVecEnv workers | {vec:.2f} | {0.85 * vec:.2f} |",
        "",
        training_line(args.run),
    ])
    lock = args.out.with_name(f".{args.out.name}.lock")
    with lock.open("w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        replace_section(args.out, "grasp", body)
    print(body)


if __name__ == "__main__":
    main()
