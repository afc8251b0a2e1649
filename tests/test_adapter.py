"""DrakeTaskEnv on the PointMassTask toy (a real MultibodyPlant, no mocks)."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from drake_tacto.envs.adapter import (
    DrakeTaskEnv,
    PointMassTask,
    drake_random_generator,
    make_task_env,
)

TIME_STEP_S = 0.05


def make_env(**task_kwargs) -> DrakeTaskEnv:
    return DrakeTaskEnv(PointMassTask(**task_kwargs), time_step_s=TIME_STEP_S)


def rollout(env, seed, actions):
    observation, _ = env.reset(seed=seed)
    trajectory = [observation]
    for action in actions:
        observation, *_ = env.step(action)
        trajectory.append(observation)
    return np.array(trajectory)


class RaisingTask(PointMassTask):
    """Its apply_action raises from the second step on."""

    def reset(self, simulator, context, np_random):
        super().reset(simulator, context, np_random)
        self.steps = 0

    def apply_action(self, simulator, context, action):
        self.steps += 1
        if self.steps >= 2:
            raise RuntimeError("actuator driver lost")
        super().apply_action(simulator, context, action)


class Tripwire(LeafSystem):
    """Throws from inside AdvanceTo once the mass passes x_max_m."""

    def __init__(self, x_max_m):
        super().__init__()
        self.x_max_m = x_max_m
        self.DeclareVectorInputPort("x", 2)
        self.DeclarePeriodicPublishEvent(1e-3, 0.0, self.check)

    def check(self, context):
        x = self.get_input_port().Eval(context)[0]
        if x > self.x_max_m:
            raise RuntimeError(f"tripwire: x = {x:.3f} m at t = {context.get_time():.3f} s")


class TripwireTask(PointMassTask):
    """The toy plant plus a Tripwire system in the diagram."""

    def build(self, rng):
        builder = DiagramBuilder()
        plant = self.add_plant(builder)
        tripwire = builder.AddSystem(Tripwire(x_max_m=0.3))
        builder.Connect(plant.get_state_output_port(), tripwire.get_input_port())
        builder.ExportInput(plant.get_actuation_input_port(), "u")
        self.plant, self.diagram = plant, builder.Build()
        return self.diagram


class TwoPhaseTask(PointMassTask):
    """A multi-phase step: push for half the step, then coast."""

    def advance(self, simulator, context, action, time_step_s):
        t0 = context.get_time()
        simulator.AdvanceTo(t0 + 0.5 * time_step_s)
        self.diagram.GetInputPort("u").FixValue(context, [0.0])
        return simulator.AdvanceTo(t0 + time_step_s)


class RandomMassTask(PointMassTask):
    """Structural randomisation: the mass is drawn at build time."""

    def build(self, rng):
        self.mass_kg = float(rng.uniform(0.5, 2.0))
        return super().build(rng)


@pytest.mark.parametrize("n_actions", [None, 3])
def test_gymnasium_check_env(n_actions):
    env = make_task_env(
        PointMassTask(n_actions=n_actions), max_episode_steps=20, time_step_s=TIME_STEP_S
    )
    gym_check_env(env.unwrapped, skip_render_check=True)


def test_sb3_check_env():
    sb3_check_env(make_env(), warn=True)


def test_same_seed_same_trajectory_different_seed_different_start():
    actions = [np.array([a], dtype=np.float32) for a in np.linspace(-1.0, 1.0, 8)]
    env_a, env_b = make_env(), make_env()
    np.testing.assert_array_equal(rollout(env_a, 7, actions), rollout(env_b, 7, actions))
    # The same env, reset again with the same seed after other episodes.
    rollout(env_a, 8, actions)
    np.testing.assert_array_equal(rollout(env_a, 7, actions), rollout(env_b, 7, actions))
    starts = {tuple(make_env().reset(seed=seed)[0]) for seed in range(5)}
    assert len(starts) == 5


def test_rebuild_on_reset_is_seeded():
    def env():
        return DrakeTaskEnv(RandomMassTask(), time_step_s=TIME_STEP_S, rebuild_on_reset=True)

    env_a, env_b = env(), env()
    env_a.reset(seed=3)
    env_b.reset(seed=3)
    assert env_a.task.mass_kg == env_b.task.mass_kg
    env_b.reset(seed=4)
    assert env_a.task.mass_kg != env_b.task.mass_kg


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_action_raises(bad):
    env = make_env()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([bad], dtype=np.float32))


def test_wrong_shape_and_discrete_out_of_space_raise():
    env = make_env()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(2))
    discrete = make_env(n_actions=3)
    discrete.reset(seed=0)
    with pytest.raises(ValueError, match="not in"):
        discrete.step(3)


def test_out_of_range_action_is_clipped():
    env_a, env_b = make_env(), make_env()
    env_a.reset(seed=1)
    env_b.reset(seed=1)
    obs_a, reward_a, *_, info_a = env_a.step(np.array([5.0]))
    obs_b, reward_b, *_, info_b = env_b.step(np.array([1.0]))
    np.testing.assert_array_equal(obs_a, obs_b)
    assert reward_a == reward_b
    assert info_a["action_clipped"] and "action_clipped" not in info_b


def test_failure_in_apply_action_truncates():
    env = DrakeTaskEnv(RaisingTask(), time_step_s=TIME_STEP_S)
    env.reset(seed=0)
    first, *_ = env.step(np.array([0.5]))
    observation, reward, terminated, truncated, info = env.step(np.array([0.5]))
    assert truncated and not terminated and reward == 0.0
    assert info["failure"] == "actuator driver lost"
    np.testing.assert_array_equal(observation, first)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.array([0.5]))
    env.reset(seed=0)  # recovers


def test_failure_inside_simulation_truncates():
    env = DrakeTaskEnv(TripwireTask(max_force_N=10.0), time_step_s=TIME_STEP_S)
    env.reset(seed=0)
    for _ in range(40):
        *_, terminated, truncated, info = env.step(np.array([1.0]))
        if truncated or terminated:
            break
    assert truncated and not terminated
    assert info["failure"].startswith("tripwire: x = 0.3")
    assert 0.0 < info["failure_time_s"] < 40 * TIME_STEP_S


def test_multi_phase_advance_and_time():
    env = DrakeTaskEnv(TwoPhaseTask(), time_step_s=TIME_STEP_S)
    env.reset(seed=0)
    for _ in range(3):
        env.step(np.array([1.0]))
    assert env.simulator.get_context().get_time() == pytest.approx(3 * TIME_STEP_S)
    one_phase = make_env()
    one_phase.reset(seed=0)
    for _ in range(3):
        one_phase.step(np.array([1.0]))
    # Coasting half of each step gives a smaller speed.
    assert env.unwrapped._last_observation[1] < one_phase._last_observation[1]


def test_time_limit_from_registration_and_helper():
    env_id = "DrakeTactoTest/PointMass-v0"
    if env_id not in gym.registry:
        gym.register(
            id=env_id,
            entry_point=lambda: DrakeTaskEnv(PointMassTask(x_limit_m=100.0), time_step_s=0.01),
            max_episode_steps=5,
        )
    for env in (
        gym.make(env_id),
        make_task_env(PointMassTask(x_limit_m=100.0), max_episode_steps=5, time_step_s=0.01),
    ):
        env.reset(seed=0)
        truncations = [env.step(np.zeros(1, dtype=np.float32))[3] for _ in range(5)]
        assert truncations == [False] * 4 + [True]


def test_class_metadata_not_overwritten():
    before = dict(DrakeTaskEnv.metadata)
    env = DrakeTaskEnv(PointMassTask(), time_step_s=0.02, render_mode="human")
    assert DrakeTaskEnv.metadata == before
    assert env.metadata["render_fps"] == pytest.approx(50.0)
    env.reset(seed=0)
    env.step(np.zeros(1))  # render() publishes the diagram: no visualiser, no error
    with pytest.raises(ValueError, match="render_mode"):
        DrakeTaskEnv(PointMassTask(), time_step_s=0.02, render_mode="rgb_array")


def test_drake_random_generator_follows_np_random():
    draws = [drake_random_generator(np.random.default_rng(5))() for _ in range(2)]
    assert draws[0] == draws[1]
    assert drake_random_generator(np.random.default_rng(6))() != draws[0]
