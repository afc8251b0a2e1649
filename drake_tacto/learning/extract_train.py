"""DQN training, evaluation and the pretraining experiments of thesis chapter 4.

Experiment: for each peg, the episodes a DQN needs to its first successful extraction, under
five pretraining conditions and several seeds:

==============  ===========================================================
condition       pretraining demonstrations
==============  ===========================================================
none            none (ε anneals over 200 steps)
same            the same peg's
other           one other peg's (vertical→slanted→curved→vertical)
other_two       the two other pegs'
all             all three pegs'
==============  ===========================================================

Episodes of an experiment run are set up like the demonstrations: the vertical peg (symmetric)
at 0°, the slanted and curved pegs at one of the thesis' orientations 0°, 45°, 90°, 135°
drawn per episode (``training_orientations``). Pretraining on a peg's demonstrations teaches
the moves of all four orientations; an agent trained at 0° alone would be pretrained mostly on
moves that jam there (9 of the 12 slanted demonstrations turn the arm sideways).

Runs are recorded one JSON line each in ``results.jsonl`` (a rerun skips finished runs), a run
that reaches ``max_episodes`` without success is censored at that budget (``censored``).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from tqdm import tqdm

from drake_tacto.envs.extract import (
    ORIENTATIONS_DEG,
    PegExtractionTask,
    make_peg_extraction_env,
)
from drake_tacto.io import atomic_write, read_json_mapping, set_aside, write_atomically
from drake_tacto.learning.extract_demos import Demonstration, load_demos
from drake_tacto.learning.extract_pegs import PEG_NAMES
from drake_tacto.learning.extract_pretrain import (
    DQNSettings,
    PretrainConfig,
    PretrainNet,
    make_dqn,
    pretrain,
)
from drake_tacto.learning.sb3_io import (
    load_replay_buffer,
    load_sb3,
    save_replay_buffer,
    save_sb3,
)

CONDITIONS = ("none", "same", "other", "other_two", "all")
MAX_EPISODE_STEPS = 40


def pretraining_pegs(peg: str, condition: str) -> list[str]:
    """The pegs whose demonstrations pretrain a run on ``peg`` under ``condition``."""
    i = PEG_NAMES.index(peg)
    others = [p for p in PEG_NAMES if p != peg]
    return {"none": [], "same": [peg], "other": [PEG_NAMES[(i + 1) % 3]],
            "other_two": others, "all": list(PEG_NAMES)}[condition]


class EpisodeTracker(BaseCallback):
    """Counts episodes, notes the first success, shows a bar, stops at success or budget.

    Logs ``extract/success`` and ``extract/episode_return`` per episode to TensorBoard.
    """

    def __init__(self, *, max_episodes: int | None = None, stop_on_success: bool = False,
                 total_timesteps: int = 0, progress: bool = True) -> None:
        super().__init__()
        self.max_episodes, self.stop_on_success = max_episodes, stop_on_success
        self.episodes = 0
        self.first_success: int | None = None
        self.first_success_orientation_deg: float | None = None
        self.returns: list[float] = []
        self.successes: list[bool] = []
        self.failures = 0
        self._ret = 0.0
        self._bar = tqdm(total=total_timesteps, unit="step", disable=not progress, delay=1.0)

    def _on_step(self) -> bool:
        self._bar.update(1)
        self._ret += float(self.locals["rewards"][0])
        if not self.locals["dones"][0]:
            return True
        info = self.locals["infos"][0]
        self.episodes += 1
        ok = bool(info.get("success"))
        self.failures += int("failure" in info)
        self.returns.append(self._ret)
        self.successes.append(ok)
        self.logger.record("extract/success", float(ok))
        self.logger.record("extract/episode_return", self._ret)
        self._ret = 0.0
        if ok and self.first_success is None:
            self.first_success = self.episodes
            self.first_success_orientation_deg = info.get("orientation_deg")
        self._bar.set_postfix(episodes=self.episodes, first_success=self.first_success)
        if self.stop_on_success and ok:
            return False
        return self.max_episodes is None or self.episodes < self.max_episodes

    def _on_training_end(self) -> None:
        self._bar.close()


class SafeCheckpoints(BaseCallback):
    """Every ``every`` steps: ``dqn_replay_buffer_<n>_steps.npz``, then ``dqn_<n>_steps.zip``.

    Both are written through a temporary file and a rename, the buffer first, so a model
    file always has its buffer beside it; the buffer is plain arrays
    (:func:`~drake_tacto.learning.sb3_io.save_replay_buffer`), not SB3's pickle.
    """

    def __init__(self, every: int, folder: Path) -> None:
        super().__init__()
        self.every, self.folder = int(every), Path(folder)

    def _on_step(self) -> bool:
        if self.n_calls % self.every == 0:
            n = self.model.num_timesteps
            save_replay_buffer(self.model, replay_buffer_path(self.folder / f"dqn_{n}_steps.zip"))
            save_sb3(self.model, self.folder / f"dqn_{n}_steps.zip")
        return True


def replay_buffer_path(checkpoint: Path) -> Path:
    """The replay buffer file written with the DQN checkpoint ``dqn_<n>_steps.zip``."""
    return checkpoint.with_name(checkpoint.stem.replace("dqn_", "dqn_replay_buffer_") + ".npz")


def latest_complete_checkpoint(folder: Path) -> Path:
    """The newest ``dqn_<n>_steps.zip`` in ``folder`` that has its replay buffer beside it.

    FileNotFoundError naming the folder when there is none: resuming without the buffer
    would train at once on a nearly empty one.
    """
    ckpts = sorted(Path(folder).glob("dqn_*_steps.zip"), key=lambda p: int(p.stem.split("_")[-2]))
    if not ckpts:
        raise FileNotFoundError(f"{folder}: no checkpoint to resume from")
    complete = [c for c in ckpts if replay_buffer_path(c).is_file()]
    if not complete:
        raise FileNotFoundError(f"{folder}: no checkpoint has its replay buffer "
                                f"({replay_buffer_path(ckpts[-1]).name} is missing)")
    return complete[-1]


def load_dqn(path: str | Path, env: Any = None, *, settings: DQNSettings | None = None) -> Any:
    """A DQN checkpoint loaded without unpickling (spaces from ``env`` or from the task)."""
    from stable_baselines3 import DQN

    # Without settings the file's own train_freq is used; with them, it must match.
    freq = None if settings is None else (settings.train_freq, "step")
    if env is None:  # the task defines its spaces without building a scene
        task = PegExtractionTask()
        return load_sb3(DQN, path, observation_space=task.observation_space,
                        action_space=task.action_space, train_freq=freq)
    return load_sb3(DQN, path, env, train_freq=freq)


def training_orientations(peg: str) -> tuple[float, ...]:
    """Hole orientations [deg] of an experiment's episodes: those of the peg's demonstrations."""
    return (0.0,) if peg == "vertical" else ORIENTATIONS_DEG


def make_train_env(peg: str, orientation_deg: float | None = 0.0, **config: Any) -> Any:
    """The extraction env for training (40-step limit, SB3 Monitor).

    ``orientation_deg=None`` draws one of ``ORIENTATIONS_DEG`` per episode.
    """
    from stable_baselines3.common.monitor import Monitor

    return Monitor(make_peg_extraction_env(peg=peg, orientation_deg=orientation_deg,
                                           max_episode_steps=MAX_EPISODE_STEPS, **config))


def train(peg: str, *, pretrained: PretrainNet | None, total_timesteps: int, seed: int,
          out_dir: str | Path, resume: bool = False, checkpoint_every: int = 500,
          orientation_deg: float = 0.0, progress: bool = True,
          settings: DQNSettings | None = None) -> tuple[Any, EpisodeTracker]:
    """Train a DQN to ``total_timesteps`` environment steps; checkpoints (model and replay
    buffer) and TensorBoard logs in ``out_dir``.

    ``resume`` continues from the newest checkpoint in ``out_dir/checkpoints`` up to the
    same total (as ``grasp train`` does); a total already reached trains nothing more.
    """
    out = Path(out_dir)
    ckpt_dir = out / "checkpoints"
    env = make_train_env(peg, orientation_deg)
    if resume:
        checkpoint = latest_complete_checkpoint(ckpt_dir)
        model = load_dqn(checkpoint, env, settings=settings)
        load_replay_buffer(model, replay_buffer_path(checkpoint))
        # Loading re-applies the first run's seed (SB3's _setup_model); a resumed run must
        # draw fresh episodes and exploration, so offset the seed by the steps done.
        model.set_random_seed(seed + model.num_timesteps)
    else:  # a fresh run: keep an earlier run's checkpoints out of a later resume's way
        moved = set_aside(out, ("checkpoints",))
        if moved is not None:
            print(f"an earlier run's checkpoints moved to {moved}")
        model = make_dqn(env, pretrained=pretrained, total_timesteps=total_timesteps, seed=seed,
                         settings=settings, tensorboard_log=str(out / "tb"))
    remaining = total_timesteps - (model.num_timesteps if resume else 0)
    tracker = EpisodeTracker(total_timesteps=max(remaining, 0), progress=progress)
    ckpt = SafeCheckpoints(checkpoint_every, ckpt_dir)
    if remaining > 0:
        model.learn(total_timesteps=remaining, callback=[tracker, ckpt],
                    reset_num_timesteps=not resume, tb_log_name="dqn")
    save_sb3(model, out / "dqn_final.zip")
    return model, tracker


def evaluate(model: Any, peg: str, *, episodes: int, seed: int,
             orientations: tuple[float, ...] = (0.0,)) -> list[dict[str, Any]]:
    """Greedy episodes of ``model``: success, steps, return, per episode."""
    rows = []
    for phi in orientations:
        env = make_peg_extraction_env(peg=peg, orientation_deg=phi,
                                      max_episode_steps=MAX_EPISODE_STEPS)
        for k in range(episodes):
            obs, _ = env.reset(seed=seed + k)
            total, steps, info, done = 0.0, 0, {}, False
            while not done:
                action, _ = model.predict(obs, deterministic=True)
                obs, r, term, trunc, info = env.step(int(action))
                total += r
                steps += 1
                done = term or trunc
            rows.append({"peg": peg, "orientation_deg": phi, "episode": k,
                         "success": bool(info.get("success")), "steps": steps,
                         "return": total})
    return rows


# --------------------------------------------------------------------------- experiments
@dataclass
class ExperimentProfile:
    """A grid of runs (see the module docstring)."""

    pegs: tuple[str, ...] = PEG_NAMES
    conditions: tuple[str, ...] = CONDITIONS
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    max_episodes: int = 300
    pretrain: PretrainConfig = field(default_factory=PretrainConfig)
    condition_seeds: dict[str, tuple[int, ...]] = field(default_factory=dict)
    """Conditions run on fewer seeds than ``seeds`` (condition → its seeds)."""

    def grid(self) -> list[tuple[str, str, int]]:
        """(peg, condition, seed) runs, seed by seed, so that an interrupted grid is balanced."""
        return [(p, c, s) for s in self.seeds for p in self.pegs for c in self.conditions
                if s in self.condition_seeds.get(c, self.seeds)]


PROFILES: dict[str, ExperimentProfile] = {
    "thesis": ExperimentProfile(),
    "reduced": ExperimentProfile(conditions=("none", "all"), seeds=(0, 1), max_episodes=30),
    # Every condition on every peg over 3 seeds, a budget of 200 episodes: about an hour on
    # one core (a censored run costs 3-5 min; docs/results-history.md, chapter 4).
    "compact": ExperimentProfile(seeds=(0, 1, 2), max_episodes=200),
    "smoke": ExperimentProfile(pegs=("vertical",), conditions=("none", "all"), seeds=(0,),
                               max_episodes=3, pretrain=PretrainConfig(epochs=20)),
}


def run_one(peg: str, condition: str, seed: int, demos: list[Demonstration], *,
            max_episodes: int, pretrain_config: PretrainConfig,
            progress: bool = False) -> dict[str, Any]:
    """Episodes to the first success of one run (censored at ``max_episodes``)."""
    pegs = pretraining_pegs(peg, condition)
    net = None
    if pegs:
        subset = [d for d in demos if d.peg in pegs]
        if not subset:
            raise ValueError(f"no demonstrations of {pegs} for condition {condition!r}")
        cfg = PretrainConfig(**{**pretrain_config.__dict__, "seed": seed})
        net = pretrain(subset, cfg).net
    phis = training_orientations(peg)
    env = make_train_env(peg, phis[0] if len(phis) == 1 else None)
    budget = max_episodes * MAX_EPISODE_STEPS
    model = make_dqn(env, pretrained=net, total_timesteps=budget, seed=seed)
    tracker = EpisodeTracker(max_episodes=max_episodes, stop_on_success=True,
                             total_timesteps=budget, progress=progress)
    start = time.perf_counter()
    model.learn(total_timesteps=budget, callback=tracker)
    first = tracker.first_success
    return {"peg": peg, "condition": condition, "seed": seed,
            "episodes_to_success": first if first is not None else max_episodes,
            "censored": first is None, "episodes": tracker.episodes,
            "orientations_deg": list(phis),
            "success_orientation_deg": tracker.first_success_orientation_deg,
            "steps": int(model.num_timesteps), "sim_failures": tracker.failures,
            "wall_s": time.perf_counter() - start}


def run_experiment(profile: ExperimentProfile, demo_paths: list[Path], out_dir: str | Path,
                   *, progress: bool = True) -> list[dict[str, Any]]:
    """Run (or resume) the grid; appends to ``out_dir/results.jsonl``; returns all rows."""
    import torch

    torch.set_num_threads(1)  # tiny networks: one thread is fastest and shares the CPU
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    check_grid_provenance(out / "grid.json", grid_provenance(profile, demo_paths))
    results = out / "results.jsonl"
    rows = read_results(results)
    if results.is_file() and results.stat().st_size and not results.read_text().endswith("\n"):
        write_atomically(results, "".join(json.dumps(r) + "\n" for r in rows))  # drop a cut line
    done = {(r["peg"], r["condition"], r["seed"]) for r in rows}
    demos = load_demos(demo_paths)
    for peg, cond, seed in tqdm(profile.grid(), desc="runs", disable=not progress):
        if (peg, cond, seed) in done:
            continue
        row = run_one(peg, cond, seed, demos, max_episodes=profile.max_episodes,
                      pretrain_config=profile.pretrain)
        rows.append(row)
        with results.open("a") as f:  # one line per finished run, on disk before the next
            f.write(json.dumps(row) + "\n")
            f.flush()
            os.fsync(f.fileno())
    return rows


def grid_provenance(profile: ExperimentProfile, demo_paths: list[Path]) -> dict[str, Any]:
    """What a grid's rows depend on: the profile and the demonstrations' bytes (SHA-256)."""
    digest = hashlib.sha256()
    for path in sorted(Path(p) for p in demo_paths):
        digest.update(path.name.encode() + b"\0" + path.read_bytes())
    return {"profile": json.loads(json.dumps(asdict(profile))), "demos_sha256": digest.hexdigest(),
            "n_demos": len(demo_paths)}


def check_grid_provenance(path: Path, provenance: dict[str, Any]) -> None:
    """Write ``provenance`` beside a new grid, or refuse to resume one made otherwise."""
    if not path.is_file():
        write_atomically(path, json.dumps(provenance, indent=1))
        return
    stored = read_json_mapping(path)
    for key in sorted(set(stored) | set(provenance)):
        if stored.get(key) != provenance.get(key):
            raise ValueError(f"{path}: key {key!r} differs from this run's ({stored.get(key)!r} "
                             f"against {provenance.get(key)!r}); resume with the same profile "
                             f"and demonstrations, or use another --out")


def read_results(path: str | Path) -> list[dict[str, Any]]:
    """Rows of a results.jsonl (empty when absent)."""
    path = Path(path)
    if not path.is_file():
        return []
    text = path.read_text()
    lines = text.splitlines()
    rows = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as err:
            if i == len(lines) - 1 and not text.endswith("\n"):
                warnings.warn(f"{path}: line {i + 1} is cut short (an interrupted write); "
                              f"its run will be run again", stacklevel=2)
                break
            raise ValueError(f"{path}: line {i + 1} is not valid JSON ({err})") from None
    return rows


def summary_table(rows: list[dict[str, Any]]) -> str:
    """Markdown table: mean (and censored count) of episodes to first success."""
    pegs = [p for p in PEG_NAMES if any(r["peg"] == p for r in rows)]
    conds = [c for c in CONDITIONS if any(r["condition"] == c for r in rows)]
    lines = ["| peg | " + " | ".join(conds) + " |", "|---" * (len(conds) + 1) + "|"]
    for peg in pegs:
        cells = []
        for c in conds:
            v = [r for r in rows if r["peg"] == peg and r["condition"] == c]
            if not v:
                cells.append("–")
                continue
            n_c = sum(r["censored"] for r in v)
            mean = np.mean([r["episodes_to_success"] for r in v])
            cells.append(f"{mean:.1f} (n={len(v)}" + (f", {n_c} censored)" if n_c else ")"))
        lines.append(f"| {peg} | " + " | ".join(cells) + " |")
    none = [r["episodes_to_success"] for r in rows if r["condition"] == "none"]
    pre = [r["episodes_to_success"] for r in rows if r["condition"] != "none"]
    if none and pre:
        ratio = np.mean(none) / max(np.mean(pre), 1e-9)
        lines.append(f"\nno pretraining: mean {np.mean(none):.1f} episodes; any pretraining: "
                     f"mean {np.mean(pre):.1f}; ratio {ratio:.2f}x (target ≥ 3x; censored runs "
                     f"count at the budget, so the ratio is a lower bound when 'none' is censored)")
        base = {(r["peg"], r["seed"]): r["episodes_to_success"] for r in rows
                if r["condition"] == "none"}
        per = []
        for c in conds:
            v = [r for r in rows if r["condition"] == c and (r["peg"], r["seed"]) in base]
            if c == "none" or not v:
                continue
            b = np.mean([base[(r["peg"], r["seed"])] for r in v])
            m = np.mean([r["episodes_to_success"] for r in v])
            per.append(f"{c} {b:.1f}/{m:.1f} = {b / max(m, 1e-9):.2f}x (n={len(v)})")
        if per:
            lines.append("\nper condition, 'none' against it on the same pegs and seeds (the "
                         "thesis: 178 episodes without pretraining, 48 \"with pretraining on "
                         "all objects\", read here as 'all'; its figure may pool every "
                         "pretraining, as the line above does): " + "; ".join(per))
    return "\n".join(lines)


def benchmark_section(rows: list[dict[str, Any]], results_dir: str | Path, *,
                      note: str = "") -> str:
    """The ``extract`` section of BENCHMARKS.md: the summary table, run counts, wall time."""
    wall = sum(r["wall_s"] for r in rows)
    steps = sum(r["steps"] for r in rows)
    budgets = sorted({r["episodes"] for r in rows if r["censored"]})
    seeds = sorted({r["seed"] for r in rows})
    lines = [
        "## Peg extraction (`drake-tacto extract evaluate --results DIR --benchmarks "
        "BENCHMARKS.md`)", "",
        f"Episodes to the first successful extraction, mean over seeds {seeds} "
        f"({len(rows)} runs from `{results_dir}`; censored runs count at their budget"
        + (f" of {budgets[-1]} episodes" if budgets else "") + "). "
        f"{steps} env steps in {wall / 60:.1f} min of training wall time "
        f"({steps / max(wall, 1e-9):.1f} steps/s).", ""]
    if note:
        lines += [note, ""]
    lines.append(summary_table(rows))
    return "\n".join(lines)


def plot_results(rows: list[dict[str, Any]], out_dir: str | Path) -> list[Path]:
    """Box plots like the thesis' figures: pretrained vs not, per peg, per condition."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    paths = []
    fig, ax = plt.subplots(figsize=(4, 3.5))
    none = [r["episodes_to_success"] for r in rows if r["condition"] == "none"]
    pre = [r["episodes_to_success"] for r in rows if r["condition"] != "none"]
    ax.boxplot([none, pre], tick_labels=["no pretraining", "pretraining"])
    ax.set_ylabel("episodes to first success")
    fig.tight_layout()
    paths.append(out / "pretrained_vs_not.png")
    atomic_write(paths[-1], lambda f: fig.savefig(f, format="png", dpi=120))
    plt.close(fig)
    pegs = [p for p in PEG_NAMES if any(r["peg"] == p for r in rows)]
    conds = [c for c in CONDITIONS if any(r["condition"] == c for r in rows)]
    fig, axes = plt.subplots(1, len(pegs), figsize=(4 * len(pegs), 3.5), squeeze=False)
    for ax, peg in zip(axes[0], pegs, strict=True):
        data = [[r["episodes_to_success"] for r in rows if r["peg"] == peg
                 and r["condition"] == c] or [math.nan] for c in conds]
        ax.boxplot(data, tick_labels=conds)
        ax.set_title(f"{peg} peg")
        ax.set_ylabel("episodes to first success")
        ax.tick_params(axis="x", rotation=30)
    fig.tight_layout()
    paths.append(out / "per_peg_conditions.png")
    atomic_write(paths[-1], lambda f: fig.savefig(f, format="png", dpi=120))
    plt.close(fig)
    return paths
