"""SB3 checkpoints and replay buffers load without unpickling anything from the file."""

import base64
import json
import pickle
import zipfile

import cloudpickle
import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import DQN, PPO

from drake_tacto.learning.sb3_io import (
    CheckpointError,
    load_replay_buffer,
    load_sb3,
    save_replay_buffer,
    save_sb3,
)


@pytest.fixture
def no_unpickling(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("something was unpickled")

    monkeypatch.setattr(cloudpickle, "loads", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)


def _rewrite_data(src, dst, edit):
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for name in zin.namelist():
            payload = zin.read(name)
            if name == "data":
                data = json.loads(payload)
                edit(data)
                payload = json.dumps(data).encode()
            zout.writestr(name, payload)


def test_ppo_round_trip_without_unpickling(tmp_path, no_unpickling):
    env = gym.make("Pendulum-v1")
    model = PPO("MlpPolicy", env, n_steps=16, batch_size=16, n_epochs=1, clip_range=0.15,
                seed=0, policy_kwargs={"net_arch": [8, 8]})
    model.learn(16)
    model.save(tmp_path / "ppo.zip")
    back = load_sb3(PPO, tmp_path / "ppo.zip", env)
    obs = np.array([[0.3, -0.2, 0.5], [1.0, 0.0, -1.0]], dtype=np.float32)
    np.testing.assert_array_equal(back.predict(obs, deterministic=True)[0],
                                  model.predict(obs, deterministic=True)[0])
    assert back.clip_range(1.0) == pytest.approx(0.15)
    back.learn(16)  # it can go on training (schedules and run state rebuilt)


def test_dqn_round_trip_and_replay_buffer(tmp_path, no_unpickling):
    env = gym.make("CartPole-v1")
    model = DQN("MlpPolicy", env, learning_starts=8, buffer_size=64, train_freq=4, seed=0,
                policy_kwargs={"net_arch": [8]})
    model.learn(40)
    model.save(tmp_path / "dqn.zip")
    path = save_replay_buffer(model, tmp_path / "buffer.npz")
    back = load_sb3(DQN, tmp_path / "dqn.zip", env, train_freq=(4, "step"))
    load_replay_buffer(back, path)
    assert back.replay_buffer.size() == model.replay_buffer.size() == 40
    np.testing.assert_array_equal(back.replay_buffer.observations,
                                  model.replay_buffer.observations)
    obs = np.array([[0.01, 0.2, -0.03, 0.1]], dtype=np.float32)
    assert back.predict(obs, deterministic=True)[0] == model.predict(obs, deterministic=True)[0]
    assert back.train_freq.frequency == 4


def test_save_sb3_records_train_freq_and_the_loader_keeps_it(tmp_path, no_unpickling):
    env = gym.make("CartPole-v1")
    model = DQN("MlpPolicy", env, learning_starts=8, buffer_size=64, train_freq=(1, "episode"),
                seed=0, policy_kwargs={"net_arch": [8]})
    path = save_sb3(model, tmp_path / "dqn.zip")
    back = load_sb3(DQN, path, env)
    assert (back.train_freq.frequency, back.train_freq.unit.value) == (1, "episode")
    with pytest.raises(CheckpointError, match=r"train_freq \(1, 'episode'\), asked to load "
                                              r"with \(4, 'step'\)"):
        load_sb3(DQN, path, env, train_freq=(4, "step"))
    # A Box of another dtype is another space.
    obs64 = gym.spaces.Box(env.observation_space.low.astype(np.float64),
                           env.observation_space.high.astype(np.float64), dtype=np.float64)
    with pytest.raises(CheckpointError, match="dtype float32, the environment's float64"):
        load_sb3(DQN, path, observation_space=obs64, action_space=env.action_space)


def test_unsafe_or_mismatched_files_are_refused(tmp_path):
    env = gym.make("Pendulum-v1")
    PPO("MlpPolicy", env, n_steps=16, batch_size=16).save(tmp_path / "ppo.zip")

    def smuggle(data):  # a pickled object SB3 would run on load
        data["payload"] = {":type:": "<class 'builtins.object'>",
                           ":serialized:": base64.b64encode(pickle.dumps(object())).decode()}

    _rewrite_data(tmp_path / "ppo.zip", tmp_path / "smuggled.zip", smuggle)
    with pytest.raises(CheckpointError, match="'payload'.*refusing to unpickle"):
        load_sb3(PPO, tmp_path / "smuggled.zip", env)
    with pytest.raises(CheckpointError, match="policy_class .*expected .*DQNPolicy"):
        load_sb3(DQN, tmp_path / "ppo.zip", observation_space=env.observation_space,
                 action_space=gym.spaces.Discrete(3))
    with pytest.raises(CheckpointError, match="observation_space has shape"):
        load_sb3(PPO, tmp_path / "ppo.zip", gym.make("MountainCarContinuous-v0"))
    narrower = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)  # Pendulum: ±2
    with pytest.raises(CheckpointError, match=r"action_space\.low"):
        load_sb3(PPO, tmp_path / "ppo.zip", observation_space=env.observation_space,
                 action_space=narrower)
    (tmp_path / "junk.npz").write_bytes(b"junk")
    model = DQN("MlpPolicy", gym.make("CartPole-v1"), buffer_size=16)
    with pytest.raises(CheckpointError, match="junk.npz"):
        load_replay_buffer(model, tmp_path / "junk.npz")
