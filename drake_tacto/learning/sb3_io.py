"""stable-baselines3 checkpoints and replay buffers without unpickling.

An SB3 ``.zip`` holds ``data`` (JSON), the network and optimizer tensors (``*.pth``) and a
version file. The JSON cloudpickles whatever is not plain JSON: the spaces, the policy and
buffer classes, schedules, the last observation. ``PPO.load`` / ``DQN.load`` unpickle
those, which runs whatever code a file carries. :func:`load_sb3` supplies every pickled
entry itself (SB3's ``custom_objects``): the spaces from the environment, after checking
the shape and bounds the JSON states in plain text; the classes the algorithm expects,
after checking the module and name; schedules rebuilt from their plain-text values; run
state (last observation, episode buffers) dropped, as SB3 itself does on a new env. An
entry it does not know is refused. The tensors are read by SB3 with
``torch.load(weights_only=True)``, which loads tensors only.

:func:`save_sb3` adds one plain JSON member, ``drake_tacto.json``, holding what SB3 keeps
only pickled and a load needs: a DQN's ``train_freq``. SB3 ignores the member.

Replay buffers (for resuming a DQN run) are saved as ``.npz`` of plain arrays
(:func:`save_replay_buffer`, :func:`load_replay_buffer`), not SB3's pickle.
"""

from __future__ import annotations

import io
import json
import re
import zipfile
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from drake_tacto.io import atomic_write, open_npz


class CheckpointError(ValueError):
    """A checkpoint that is missing, corrupt, unsafe or made for other spaces."""


# Entries SB3 keeps only to continue a run in the same process; a load into a fresh env
# resets them (SB3 does the same with ``_last_obs`` when it is given an env).
_RUN_STATE = ("_last_obs", "_last_episode_starts", "_last_original_obs", "ep_info_buffer",
              "ep_success_buffer")
_BUFFER_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones",
                  "timeouts")


def _algorithm_classes(algo: type) -> dict[str, type]:
    """The classes an algorithm's checkpoint may name: policy and buffer."""
    from stable_baselines3 import DQN, PPO
    from stable_baselines3.common.buffers import ReplayBuffer, RolloutBuffer
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.dqn.policies import DQNPolicy

    if issubclass(algo, PPO):
        return {"policy_class": ActorCriticPolicy, "rollout_buffer_class": RolloutBuffer}
    if issubclass(algo, DQN):
        return {"policy_class": DQNPolicy, "replay_buffer_class": ReplayBuffer}
    raise TypeError(f"load_sb3 supports PPO and DQN, not {algo.__name__}")


_META_MEMBER = "drake_tacto.json"


def _stored_train_freq(path: Path) -> tuple[int, str] | None:
    """The ``train_freq`` :func:`save_sb3` recorded in ``path`` (None: not recorded)."""
    with zipfile.ZipFile(path) as z:
        if _META_MEMBER not in z.namelist():
            return None
        try:
            meta = json.loads(z.read(_META_MEMBER).decode())
            if meta["train_freq"] is None:  # an algorithm without one (PPO)
                return None
            n, unit = meta["train_freq"]
            return int(n), str(unit)
        except (KeyError, TypeError, ValueError) as err:
            raise CheckpointError(f"{path}: member {_META_MEMBER!r} has no readable "
                                  f"'train_freq' ({err})") from None


def _read_data(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    if not zipfile.is_zipfile(path):
        raise CheckpointError(f"{path}: not a zip file (corrupt or not an SB3 checkpoint)")
    try:
        with zipfile.ZipFile(path) as z:
            names = set(z.namelist())
            bad = z.testzip()
            if bad is not None or not {"data", "policy.pth"} <= names:
                raise CheckpointError(f"{path}: damaged SB3 checkpoint (member {bad!r}; "
                                      f"has {sorted(names)})")
            data = json.loads(z.read("data").decode())
    except CheckpointError:
        raise
    except (zipfile.BadZipFile, UnicodeDecodeError, json.JSONDecodeError, OSError) as err:
        raise CheckpointError(f"{path}: unreadable SB3 checkpoint: {err}") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"{path}: 'data' is not a JSON object")
    return data


def _parse_array(path: Path, key: str, text: Any) -> np.ndarray:
    """An array printed by numpy (``'[-4.1  0. ...]'``) back to numbers."""
    if not isinstance(text, str):
        raise CheckpointError(f"{path}: {key} is {text!r}, expected numpy's text of an array")
    tokens = text.replace("[", " ").replace("]", " ").split()
    try:
        return np.array([float(t) for t in tokens])
    except ValueError:
        raise CheckpointError(f"{path}: cannot read {key} = {text!r}") from None


def _check_space(path: Path, key: str, entry: dict[str, Any], space: gym.Space) -> None:
    """The JSON's description of a space against the env's space (shape, bounds, n)."""
    kind = entry.get(":type:", "")
    if isinstance(space, gym.spaces.Box):
        if "Box" not in kind:
            raise CheckpointError(f"{path}: {key} is {kind}, the environment's is a Box")
        shape = tuple(entry.get("_shape", ()))
        dtype = entry.get("dtype")
        if dtype is not None and np.dtype(str(dtype)) != space.dtype:
            raise CheckpointError(f"{path}: {key} has dtype {dtype}, the environment's "
                                  f"{space.dtype}")
        if shape != space.shape:
            raise CheckpointError(f"{path}: {key} has shape {shape}, the environment's "
                                  f"{space.shape}")
        for bound, mine in (("low", space.low), ("high", space.high)):
            theirs = _parse_array(path, f"{key}.{bound}", entry.get(bound))
            if theirs.size != mine.size or not np.allclose(theirs, mine.ravel(), rtol=1e-6,
                                                           atol=1e-6):
                raise CheckpointError(f"{path}: {key}.{bound} {theirs} does not match the "
                                      f"environment's {mine.ravel()}")
    elif isinstance(space, gym.spaces.Discrete):
        if "Discrete" not in kind:
            raise CheckpointError(f"{path}: {key} is {kind}, the environment's is Discrete")
        n, start = entry.get("n"), entry.get("start", "0")
        if str(n) != str(int(space.n)) or str(start) != str(int(space.start)):
            raise CheckpointError(f"{path}: {key} is Discrete({n}, start={start}), the "
                                  f"environment's Discrete({space.n}, start={space.start})")
    else:
        raise CheckpointError(f"{path}: {key}: spaces of type {type(space).__name__} are "
                              "not supported")


def _check_class(path: Path, key: str, entry: dict[str, Any], cls: type) -> None:
    module = entry.get("__module__")
    init = str(entry.get("__init__", ""))
    if module != cls.__module__ or f"{cls.__name__}.__init__" not in init:
        raise CheckpointError(f"{path}: {key} is {module}.{init.split(' ')[1] if ' ' in init else '?'}"
                              f", expected {cls.__module__}.{cls.__name__}")


def _constant_schedule(path: Path, key: str, entry: dict[str, Any]) -> float:
    match = re.fullmatch(r"ConstantSchedule\(val=([-+0-9.eE]+)\)",
                         str(entry.get("value_schedule", "")))
    if match is None:
        raise CheckpointError(f"{path}: {key} is not a constant schedule "
                              f"({entry.get('value_schedule')!r}); only constants load safely")
    return float(match.group(1))


def safe_custom_objects(path: str | Path, algo: type, observation_space: gym.Space,
                        action_space: gym.Space, *,
                        train_freq: tuple[int, str] | None = None) -> dict[str, Any]:
    """SB3 ``custom_objects`` that replace every pickled entry of ``path``'s ``data``.

    ``train_freq`` (a DQN's, e.g. ``(4, "step")``): None takes the one :func:`save_sb3`
    recorded, or SB3's default ``(4, "step")`` for a file without it.

    Raises:
        CheckpointError: a missing or corrupt file, spaces or classes that do not match,
            a non-constant PPO clip range, a ``train_freq`` other than the recorded one, or
            a pickled entry this loader does not know.
    """
    from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit

    path = Path(path)
    data = _read_data(path)
    stored = _stored_train_freq(path)
    if train_freq is not None and stored is not None and (
            int(train_freq[0]), str(train_freq[1])) != stored:
        raise CheckpointError(f"{path}: trained with train_freq {stored}, asked to load with "
                              f"{tuple(train_freq)}")
    train_freq = train_freq or stored or (4, "step")
    classes = _algorithm_classes(algo)
    spaces = {"observation_space": observation_space, "action_space": action_space}
    custom: dict[str, Any] = {}
    for key, entry in data.items():
        if not (isinstance(entry, dict) and ":serialized:" in entry):
            continue
        if key in spaces:
            _check_space(path, key, entry, spaces[key])
            custom[key] = spaces[key]
        elif key in classes:
            _check_class(path, key, entry, classes[key])
            custom[key] = classes[key]
        elif key in _RUN_STATE:
            custom[key] = None
        elif key in ("lr_schedule", "exploration_schedule"):
            custom[key] = None  # rebuilt by _setup_model from plain JSON fields
        elif key == "clip_range":
            custom[key] = _constant_schedule(path, key, entry)
        elif key == "train_freq":
            custom[key] = TrainFreq(int(train_freq[0]), TrainFrequencyUnit(train_freq[1]))
        else:
            raise CheckpointError(f"{path}: entry {key!r} ({entry.get(':type:')}) is pickled "
                                  "and unknown to the safe loader; refusing to unpickle it")
    for key in spaces:
        if key not in custom:
            raise CheckpointError(f"{path}: 'data' has no {key}")
    return custom


def load_sb3(algo: type, path: str | Path, env: Any = None, *,
             observation_space: gym.Space | None = None, action_space: gym.Space | None = None,
             device: str = "cpu", train_freq: tuple[int, str] | None = None) -> Any:
    """``algo.load(path)`` (PPO or DQN) without unpickling anything from the file.

    The spaces come from ``env`` (a gymnasium env or a VecEnv) or from the two keyword
    arguments; the checkpoint must describe the same spaces. ``train_freq``: a DQN's
    training frequency, which SB3 stores only pickled (see :func:`safe_custom_objects`).

    Raises:
        CheckpointError: see :func:`safe_custom_objects`; also a file SB3 cannot load.
    """
    path = Path(path)
    obs_space = observation_space or getattr(env, "observation_space", None)
    act_space = action_space or getattr(env, "action_space", None)
    if obs_space is None or act_space is None:
        raise ValueError("load_sb3 needs env or both observation_space and action_space")
    custom = safe_custom_objects(path, algo, obs_space, act_space, train_freq=train_freq)
    try:
        return algo.load(path, env=env, device=device, custom_objects=custom)
    except Exception as err:  # SB3/torch raise many types on a damaged file
        raise CheckpointError(f"{path}: cannot load as a {algo.__name__} checkpoint: "
                              f"{err}") from None


def save_sb3(model: Any, path: str | Path) -> Path:
    """``model.save`` plus the ``drake_tacto.json`` member, through a temporary file and a
    rename (no half-written zips)."""
    buffer = io.BytesIO()
    model.save(buffer)
    freq = getattr(model, "train_freq", None)
    meta = {"train_freq": [int(freq.frequency), freq.unit.value] if freq is not None else None}
    with zipfile.ZipFile(buffer, "a") as z:
        z.writestr(_META_MEMBER, json.dumps(meta))
    return atomic_write(path, lambda f: f.write(buffer.getvalue()))


def save_replay_buffer(model: Any, path: str | Path) -> Path:
    """The model's replay buffer as an ``.npz`` of plain arrays (atomic)."""
    buf = model.replay_buffer
    arrays = {name: getattr(buf, name) for name in _BUFFER_ARRAYS}
    arrays["pos"] = np.array(buf.pos)
    arrays["full"] = np.array(buf.full)
    path = Path(path).with_suffix(".npz")
    return atomic_write(path, lambda f: np.savez(f, **arrays))


def load_replay_buffer(model: Any, path: str | Path) -> None:
    """Fills the model's replay buffer from :func:`save_replay_buffer`'s file.

    Raises:
        CheckpointError: a missing array or one whose shape differs from the buffer's.
    """
    path, buf = Path(path), model.replay_buffer
    try:
        with open_npz(path) as z:
            arrays = {name: z[name] for name in (*_BUFFER_ARRAYS, "pos", "full")}
    except (KeyError, ValueError, OSError, zipfile.BadZipFile) as err:
        raise CheckpointError(f"{path}: not a replay buffer file: {err}") from None
    for name in _BUFFER_ARRAYS:
        mine = getattr(buf, name)
        if arrays[name].shape != mine.shape:
            raise CheckpointError(f"{path}: {name} has shape {arrays[name].shape}, the "
                                  f"buffer's {mine.shape}")
        mine[...] = arrays[name]
    buf.pos, buf.full = int(arrays["pos"]), bool(arrays["full"])
