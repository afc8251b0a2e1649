"""PegExtraction-v0 physics: the planner extracts each peg along its channel, a straight pull
does not where the channel bends, the moves go where their labels say, the reward branches."""

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from pydrake.math import RigidTransform, RotationMatrix

import drake_tacto.envs  # noqa: F401 (registration)
from drake_tacto import DIAGRAMS_DIR
from drake_tacto.envs.extract import (
    ORIENTATIONS_DEG,
    ExtractionConfig,
    PegExtractionTask,
    make_peg_extraction_env,
    reward_terms,
    unwrap_task,
)
from drake_tacto.learning.extract_motion import (
    ACTIONS,
    EndEffectorTarget,
    MotionConfig,
    action_index,
    apply_action,
    target_from_pose,
)
from drake_tacto.learning.extract_planner import (
    ChannelPlanner,
    PlannerConfig,
    straight_pull_actions,
)
from drake_tacto.scene import load_scenario

warnings.filterwarnings("ignore", category=DeprecationWarning)

_ENVS: dict[str, gym.Env] = {}


def env_of(peg: str) -> gym.Env:
    """One env per peg for the whole module (building costs about a second), grasping at
    the nominal point (the geometric checks below measure the channel, not grasp errors)."""
    if peg not in _ENVS:
        _ENVS[peg] = make_peg_extraction_env(peg=peg, orientation_deg=0.0, max_episode_steps=45,
                                             grasp_jitter_m=0.0)
    return _ENVS[peg]


def run(env: gym.Env, choose, n: int) -> tuple[list[float], dict]:
    rewards, info = [], {}
    task = unwrap_task(env)
    for _ in range(n):
        _, r, term, trunc, info = env.step(choose(task))
        rewards.append(r)
        if term or trunc:
            break
    return rewards, info


@pytest.mark.parametrize("peg", ["vertical", "slanted", "curved"])
def test_planner_extracts_each_peg_along_its_channel(peg):
    env = env_of(peg)
    env.reset(seed=0)
    task = unwrap_task(env)
    planner = ChannelPlanner(task.spec, task.built.X_WH, task.target, task.built.commander.p_WJ,
                             task.config.motion, PlannerConfig(), np.random.default_rng(0))
    # Two points of the shank inside the channel: its deep end and the mouth point.
    deep = task.spec.peg_boxes()[-1]
    pts = np.array([deep.X.multiply([0.0, 0.0, -deep.size[2] / 2]), np.zeros(3)]).T
    path = np.array([task.spec.peg_pose_on_path(s).multiply(pts) for s in np.linspace(0, 1, 401)])
    slips, deviations = [], []

    def choose(t):
        ctx = t.built.simulator.get_context()
        slips.append(t.slip_m(ctx))
        now = (t.built.X_WH.inverse() @ t._measure(ctx)["X_WP"]).multiply(pts)
        deviations.append(np.min(np.max(np.linalg.norm(path - now, axis=1), axis=1)))
        return planner.choose(t.target)

    rewards, info = run(env, choose, 40)
    assert info["success"] and not info["lost"]
    assert rewards[-1] == 1.0  # reward branch (c)
    assert max(slips) < 0.003  # the peg followed the hand...
    # ... and stayed on the channel's path: both shank points within 5 mm of a path pose
    # (3 mm clearance; a single 5 mm step across a 45° channel is 3.5 mm off its axis).
    assert max(deviations) < 0.005, max(deviations)


def test_the_curved_channel_seen_from_the_arm_is_the_same_at_every_orientation():
    """The curved hole moves on the circle about joint 1's axis, its bend plane through the
    axis: at every orientation the same distance and the same bearing relative to the arm."""
    task = PegExtractionTask(ExtractionConfig(peg="curved"))
    placements = []
    for phi in ORIENTATIONS_DEG:
        task.build_for(phi)
        b = task.built
        p_JH = b.X_WH.translation() - b.commander.p_WJ
        bearing = math.atan2(p_JH[1], p_JH[0])
        X_AH = RigidTransform(RotationMatrix.MakeZRotation(bearing)).inverse() @ \
            RigidTransform(b.X_WH.rotation(), [*p_JH[:2], b.X_WH.translation()[2]])
        placements.append(X_AH)
        assert math.degrees(bearing) == pytest.approx(phi, abs=1e-9)
    for X in placements[1:]:
        np.testing.assert_allclose(X.GetAsMatrix4(), placements[0].GetAsMatrix4(), atol=1e-12)


@pytest.mark.parametrize("peg", ["vertical", "slanted", "curved"])
def test_extraction_path_is_reachable_at_every_orientation_with_a_pitch_margin(peg):
    """The arm can follow the whole path, at each of the thesis' orientations, with the jaws
    one pitch step (5°) off: a hole whose exit lies at the edge of the reach (the slanted one
    at 0.20 m, pulled out away from the base at 0°) lets one wrong pitch key end every later
    move in an IK failure, and the peg can never come out."""
    task = PegExtractionTask(ExtractionConfig(peg=peg))
    phis = (0.0,) if peg == "vertical" else ORIENTATIONS_DEG
    for phi in phis:
        task.build_for(phi)
        b = task.built
        grasp = task.grasp_target()
        X_PE = b.X_WH.inverse() @ grasp.pose(b.commander.p_WJ)
        q = b.commander.solve(grasp)
        for dpitch in (-task.config.motion.pitch_step_rad, 0.0, task.config.motion.pitch_step_rad):
            for s in np.linspace(0.0, 1.0, 11):
                t = target_from_pose(b.X_WH @ task.spec.peg_pose_on_path(s) @ X_PE,
                                     b.commander.p_WJ)
                t = EndEffectorTarget(t.p_WE, t.pitch_rad + dpitch)
                try:
                    q = b.commander.solve(t, q_seed=q)
                except ValueError:
                    pytest.fail(f"{peg} at {phi}°: path s={s:.1f} out of reach with the jaws "
                                f"{math.degrees(dpitch):+.0f}° off")


def test_experiment_episodes_use_the_demonstrations_orientations():
    """Pretraining on a peg's demonstrations helps on the orientations they show."""
    from drake_tacto.learning.extract_demos import thesis_demo_plan
    from drake_tacto.learning.extract_train import training_orientations

    for peg in ("vertical", "slanted", "curved"):
        shown = sorted({phi for p, phi, _ in thesis_demo_plan() if p == peg})
        assert sorted(training_orientations(peg)) == shown


@pytest.mark.parametrize("peg", ["slanted", "curved"])
def test_straight_pull_does_not_extract_where_the_channel_bends(peg):
    env = env_of(peg)
    env.reset(seed=0)
    pulls = iter(straight_pull_actions(20))
    _, info = run(env, lambda t: next(pulls), 20)
    assert not info["success"]
    assert info["lost"] or info["peg_height_m"] < -0.01


def test_moves_are_as_labelled_kinematically():
    p_WJ = np.array([0.012, 0.0, 0.087])
    start = EndEffectorTarget(np.array([0.2, 0.05, 0.07]), math.pi / 2)
    m = MotionConfig()
    yaw = start.heading_rad(p_WJ)
    x_A = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    r = np.linalg.norm(start.p_WE[:2] - p_WJ[:2])
    expected = {"x+": (m.step_m * x_A, 0.0), "x-": (-m.step_m * x_A, 0.0),
                "z+": (np.array([0, 0, m.step_m]), 0.0), "z-": (np.array([0, 0, -m.step_m]), 0.0),
                "pitch+": (np.zeros(3), m.pitch_step_rad),
                "pitch-": (np.zeros(3), -m.pitch_step_rad)}
    for name, (dp, dpitch) in expected.items():
        new = apply_action(start, action_index(name), p_WJ, m)
        np.testing.assert_allclose(new.p_WE - start.p_WE, dp, atol=1e-12)
        assert new.pitch_rad - start.pitch_rad == pytest.approx(dpitch)
    for name, sign in (("yaw+", 1.0), ("yaw-", -1.0)):
        new = apply_action(start, action_index(name), p_WJ, m)
        assert new.heading_rad(p_WJ) - yaw == pytest.approx(sign * m.yaw_step_rad)
        assert np.linalg.norm(new.p_WE[:2] - p_WJ[:2]) == pytest.approx(r)
        assert new.p_WE[2] == start.p_WE[2]
    with pytest.raises(ValueError, match="unknown action"):
        action_index("jump")


def test_each_action_moves_the_simulated_end_effector_as_labelled():
    """From a partly lifted peg, each move's measured displacement follows its label."""
    env = env_of("vertical")
    task = unwrap_task(env)
    m = task.config.motion
    for a, name in enumerate(ACTIONS):
        obs0, _ = env.reset(seed=0)
        for _ in range(2):
            obs0, *_ = env.step(action_index("z+"))
        obs1, *_ = env.step(a)
        d = obs1 - obs0  # [cm] in the start's heading frame, pitch and yaw [rad]
        axis = {"x": 0, "z": 2, "pitch": 3, "yaw": 4}[name[:-1]]
        sign = 1.0 if name.endswith("+") else -1.0
        full = 100 * m.step_m if axis in (0, 2) else (
            m.pitch_step_rad if axis == 3 else m.yaw_step_rad)
        assert sign * d[axis] > 0.5 * full, (name, d[:5])
        others = [i for i in (0, 2) if i != axis]
        assert all(abs(d[i]) < 0.5 * 100 * m.step_m for i in others), (name, d[:5])


def test_reward_branches():
    cfg = ExtractionConfig()
    p0 = np.array([0.09, 0.09])
    terms = reward_terms(success=True, pressure=p0 + 0.3, pressure0=p0, dz_m=0.0, config=cfg)
    assert terms["reward"] == 1.0                                           # (c)
    terms = reward_terms(success=False, pressure=p0 + [0.0, 0.06], pressure0=p0, dz_m=0.005,
                         config=cfg)
    assert terms["reward"] == -0.5 and terms["rubbing"] == 1.0              # (a)
    terms = reward_terms(success=False, pressure=p0 + 0.01, pressure0=p0, dz_m=0.005, config=cfg)
    assert terms["reward"] == pytest.approx(cfg.height_reward)              # (b) up
    terms = reward_terms(success=False, pressure=p0, pressure0=p0, dz_m=-0.0025, config=cfg)
    assert terms["reward"] == pytest.approx(-0.5 * cfg.height_reward)       # (b) down
    terms = reward_terms(success=False, pressure=p0, pressure0=p0, dz_m=0.005, config=cfg,
                         lost=True)
    assert terms["reward"] == cfg.lost_reward == -0.5                       # grip lost
    terms = reward_terms(success=True, pressure=p0, pressure0=p0, dz_m=0.005, config=cfg,
                         lost=True)
    assert terms["reward"] == 1.0                                           # out wins


def test_losing_the_peg_is_penalised_in_simulation():
    """Pulling the slanted peg straight up at 0° jams it and it slides out of the grip: the
    rising steps earn the height reward, the step that loses the peg −0.5 and ends it."""
    env = env_of("slanted")
    env.reset(seed=0)
    rewards, info = run(env, lambda t: action_index("z+"), 10)
    assert info["lost"] and not info["success"] and len(rewards) < 10
    assert rewards[-1] == -0.5
    assert all(0.0 < r <= 0.1 + 1e-9 for r in rewards[:-1])


def test_rubbing_against_the_wall_is_penalised_in_simulation():
    """Turning the arm pushes the peg sideways into the wall: the pads' pressures move."""
    env = env_of("vertical")
    env.reset(seed=0)
    rewards, info = run(env, lambda t: action_index("yaw+"), 3)
    assert -0.5 in rewards and info["pressure_change"] > 0.05
    env.reset(seed=0)
    rewards, _ = run(env, lambda t: action_index("z+"), 2)
    assert rewards == [pytest.approx(0.1, abs=0.02)] * 2


def test_registered_env_passes_the_checker():
    from gymnasium.utils.env_checker import check_env

    env = gym.make("drake_tacto/PegExtraction-v0", peg="vertical")
    from drake_tacto.learning.extract_train import MAX_EPISODE_STEPS

    assert env.spec.max_episode_steps == MAX_EPISODE_STEPS == 40
    check_env(env.unwrapped, skip_render_check=True)
    obs_a, _ = env.reset(seed=3)
    obs_b, _ = env.reset(seed=3)
    np.testing.assert_array_equal(obs_a, obs_b)
    assert env.observation_space.contains(obs_a)


def test_episodes_differ_by_seed_and_repeat_with_it():
    """Each reset draws its own sensor noise and grasp point from the seed: training,
    demonstrations and evaluation never replay one another's episodes."""
    env = make_peg_extraction_env(peg="slanted", orientation_deg=45.0)
    task = unwrap_task(env)
    runs = {}
    for seed in (1, 2, 1):
        env.reset(seed=seed)
        p_WE = task.target.p_WE.copy()
        o, *_ = env.step(action_index("z+"))
        runs.setdefault(seed, []).append((task.sensor_seed, task.grasp_error_m, p_WE, o))
    (s1, e1, p1, o1), (s2, e2, p2, o2), (s1b, e1b, p1b, o1b) = runs[1][0], runs[2][0], runs[1][1]
    assert (s1, e1) == (s1b, e1b)
    np.testing.assert_array_equal(p1, p1b)
    np.testing.assert_array_equal(o1, o1b)
    assert s1 != s2 and e1 != e2
    assert all(abs(e) <= task.config.grasp_jitter_m for e in e1 + e2)
    assert not np.array_equal(o1, o2)
    # The hand grasps at the drawn point: the targets differ by the drawn errors (1 mm scale).
    assert abs(p1[2] - p2[2]) == pytest.approx(abs(e1[1] - e2[1]), abs=1e-12)
    assert np.linalg.norm(p1[:2] - p2[:2]) == pytest.approx(abs(e1[0] - e2[0]), abs=1e-12)


def test_arm_ik_reaches_a_grasp_point_that_stalls_the_solver_from_its_default_seed():
    """The curved hole at 90° with a jittered grasp point: from the plant's default
    positions the solver stalled (the run of a DQN grid stopped there); the retry from joint
    1 at the target's yaw reaches it."""
    from drake_tacto.kinematics import end_effector_pose, solve_arm_ik

    task = PegExtractionTask(ExtractionConfig(peg="curved"))
    task.build_for(90.0)
    plant, arm = task.built.scene.plant, task.built.commander.arm
    p_WE = np.array([0.012052011905075488, 0.1888148531795158, 0.06737975796280617])
    q = solve_arm_ik(plant, arm, p_WE, math.pi / 2)
    context = plant.CreateDefaultContext()
    positions = plant.GetPositions(context, arm)
    positions[:4] = q
    plant.SetPositions(context, arm, positions)
    np.testing.assert_allclose(end_effector_pose(plant, context).translation(), p_WE, atol=2e-4)


def test_steps_that_end_between_sensor_blocks_are_refused():
    """An observation at a step's end reads the latest block: a step of 1.5 blocks would read
    samples up to half a block old."""
    period = load_scenario(DIAGRAMS_DIR / "peg_vertical.yaml").tactile.update_period_s
    for key in ("step_time_s", "settle_s"):
        with pytest.raises(ValueError, match=rf"ExtractionConfig\.{key} .* whole number of "
                                             rf"sensor blocks \(peg_vertical\.yaml: "
                                             rf"tactile\.update_period_s = {period} s\)"):
            PegExtractionTask(ExtractionConfig(**{key: 1.5 * period}))
