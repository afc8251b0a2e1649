"""Grasp approach under positional uncertainty (thesis chapter 3): ``drake_tacto/GraspApproach-v0``.

The OpenMANIPULATOR-X with a tactile module on each jaw tries to grasp the 30 x 30 x 60 mm
cuboid at a "camera" estimate of its position that is wrong along the tangential axis y
(the axis the base rotation corrects). Each env step is one grasp attempt; the agent
corrects the target between attempts from what the sensors felt.

Spec sheet
----------
=================  =====================================================================
Action             Box([-1], [1]) float32: correction a; the next target is
                   ``y_{i+1} = y_i + step_m * a`` along the tangential axis (thesis step
                   algorithm; ``step_m`` default 0.04 m, see "Defaults" below). Out-of-range
                   values are clipped (``info["action_clipped"]``); NaN or inf raise
                   ValueError. The target stays within ``max_offset_m`` of the estimate
                   and within the workspace, |y| <= ``workspace_y_m``.
Observation        Box float32 (14), the sensors at the grasp moment (end of the close
                   phase) of the last attempt and the robot's own last command; at reset
                   the no-contact values and zeros:
                   [0:4] joint efforts j1..j4 [N·m] (``arm.efforts_Nm``);
                   [4:6] barometer level of module_left, module_right: counts divided by
                   the module's counts at home (1 = no contact);
                   [6:9], [9:12] tilt of each module's chip: its Madgwick orientation
                   (``<m>.q_WC``) against its rest orientation on the arm from the
                   joint encoders' forward kinematics, a rotation vector in the chip
                   frame [rad] (heading-free, see :func:`tilt_vector`);
                   [12] the last correction a (clipped; 0 before the first attempt);
                   [13] the target's offset from the camera estimate,
                   ``(y_target - y_est) / max_offset_m`` in [-1, 1]. The last two are the
                   robot's own commands, not the object's pose: without them the
                   memoryless policy cannot tell a first contact from the return of an
                   overshoot and loops between the two edges of the cuboid.
Reward             thesis eq. (reward): +0.5 lifted and held (d, success); otherwise −0.1
                   for one of: one-sided (c) exactly one barometer level above
                   1 + ``pressure_rise``; collision (a) a tilt above
                   ``collision_tilt_rad`` or a guarded-descent stop; no grasp (b) the
                   rest. Exactly one branch applies per attempt (``info["outcome"]``; each
                   term is also in ``info`` as ``reward_<branch>``).
Start              arm at home (0.16, 0, 0.10 m, jaws down, open); cuboid at
                   (0.16, 0, 0.03) m plus U(±``object_jitter_m``) in x and y; estimate
                   ``y_est = y_true + N(error_mean_m, error_std_m)``.
Termination        success; excessive pressure (a barometer rise above
                   ``excessive_rise``); wrong contact (orientation change above
                   ``wrong_contact_tilt_rad``, or the cuboid knocked over: tilted more than
                   45°, judged from its true state). Truncation: 50 attempts (TimeLimit),
                   or a simulation failure (``info["failure"]``).
=================  =====================================================================

Who sees what: the observation and the reward branches (a)–(c) come from simulated sensors
only. The *environment* judges success (d) and the knocked-over cuboid from the object's
true state (the cuboid rose by at least ``lift_min_m`` and slid less than ``slip_max_m``
down the jaws during the hold), as the experimenter on the rig did.

One attempt (``attempt_s`` = 0.85 s of simulated time, 10 ms control ticks):
open the jaws and move above the target at ``hover_z_m`` (0.15 s), descend to
``grasp_z_m`` (0.20 s; guarded: the descent stops when a joint-2/3 effort departs from its
hover value by ``guard_effort_Nm``, so a jaw landing on the cuboid does not crush or topple
it), close (0.20 s, force-limited jaws), lift back to the hover height (0.20 s) and hold
(0.10 s). The grasp moment is the end of the close phase.

Defaults (measured by simulation with sensor noise; tests/test_grasp_env.py checks three
points): the open gap between the
skins is 50 mm and the cuboid 30 mm wide. Measured over the camera error e: |e| <= 13 mm is
grasped directly (the first closing jaw pushes the cuboid to the middle; both barometers
read about 1.15, i.e. the 5 N jaw force); at about 15 mm one skin lands on the cuboid's
edge (one-sided pressure, tilt about 15°); 17-25 mm a skin lands on the top face (tilt
5-10°, guarded stop); 30-56 mm the jaw lands on it (guarded stop: joint-2 effort about
+0.9 N·m against −0.4 N·m free; no pressure, no tilt); beyond about 58 mm nothing is
touched. With the thesis' σ = 0.02 m, 48% of the estimates are grasped directly. The
thesis' step of 0.005 m per attempt needs 2.5 attempts on average even for an oracle that
knows the side and distance, so the "about 2 attempts" result is unreachable with it:
``step_m`` defaults to 0.04 m (one correction spans most of the contact band; oracle 1.5
attempts); ``step_m=0.005`` restores the thesis value. ``info`` carries the ground truth
(true position, error, object offset) for logging only; the observation never does.

The first phase of every attempt is the move above the target (from home for the first
one). Every attempt, the first included, applies the action it is given: the first target is
the camera estimate moved by ``step_m`` times the first action, which a policy computes from
the reset observation (no contact yet); an action of 0 starts at the estimate.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.analysis import Simulator, SimulatorStatus
from pydrake.systems.framework import Context, Diagram, DiagramBuilder, LeafSystem

from drake_tacto.builder import Scene, build_scene
from drake_tacto.envs.adapter import DrakeTaskEnv, Task
from drake_tacto.kinematics import end_effector_pose, solve_arm_ik
from drake_tacto.scene import load_scenario

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_SCENE = REPO_ROOT / "diagrams" / "arm_cuboid.yaml"
JAWS_DOWN_PITCH_RAD = np.pi / 2
GRIPPER_OPEN_M = 0.019
OBS_SIZE = 14
MODULES = ("module_left", "module_right")
MAX_EPISODE_STEPS = 50
OUTCOMES = ("success", "collision", "one_sided", "no_grasp")


@dataclass
class GraspConfig:
    """Every parameter of the grasp-approach task (SI units)."""

    scene: str = str(DEFAULT_SCENE)
    """Scene file (the chapter 3 arm scene by default)."""
    error_mean_m: float = 0.0
    """Mean of the camera error along y [m]."""
    error_std_m: float = 0.02
    """Standard deviation of the camera error along y [m] (thesis: 0.02)."""
    step_m: float = 0.04
    """Target correction per unit action [m] (thesis: 0.005; see the module docstring)."""
    max_offset_m: float = 0.08
    """The target stays within this distance of the camera estimate [m]."""
    workspace_y_m: float = 0.12
    """... and within |y| <= this [m] (the jaws-down IK reaches about 0.14 m at x = 0.16)."""
    object_xy_m: tuple[float, float] = (0.16, 0.0)
    """Nominal cuboid position on the table [m]."""
    object_jitter_m: float = 0.005
    """Half-width of the uniform jitter of the true cuboid position in x and y [m]."""
    hover_z_m: float = 0.08
    """End-effector height above the target between attempts [m] (jaw tips clear the top)."""
    grasp_z_m: float = 0.035
    """End-effector height of the grasp [m] (skins on the cuboid's upper half)."""
    close_cmd_m: float = -0.005
    """Jaw command of the close phase [m]: on nothing the skins stop 2 mm apart (at the
    scene's full close, −0.010, they squeeze each other); on the cuboid the jaws stall at
    the scene's force limit."""
    move_s: float = 0.15
    descend_s: float = 0.20
    close_s: float = 0.20
    lift_s: float = 0.20
    hold_s: float = 0.10
    """Phase durations of one attempt [s] (multiples of ``tick_s``)."""
    tick_s: float = 0.01
    """Control tick of the attempt sequencer [s]."""
    settle_s: float = 0.15
    """Still at home before the first attempt [s]: the barometers' home reading and the
    Madgwick filters' initialisation (from samples after ``madgwick_start_s``, once the
    skins have come to rest on their mounts, about 0.1 s after the start)."""
    madgwick_start_s: float = 0.03
    """Overrides the scene's Madgwick start time [s] so the filters start from a still arm."""
    guard_effort_Nm: float = 0.5
    """Guarded descent: stop when a joint-2/3 effort departs this far from hover [N·m]."""
    collision_tilt_rad: float = 0.05
    """(a) collision: a module's orientation change above this [rad] (about 2.9°)."""
    pressure_rise: float = 0.04
    """(b)/(c): a barometer level above 1 + this counts as pressed (about 2 N)."""
    excessive_rise: float = 0.30
    """Terminal: a barometer level above 1 + this (about 15 N) is excessive pressure."""
    wrong_contact_tilt_rad: float = 0.6
    """Terminal: a module's orientation change above this [rad] is a wrong contact."""
    lift_min_m: float = 0.025
    """Success: the cuboid rose at least this much at the end of the hold [m]."""
    slip_max_m: float = 0.003
    """Success: the cuboid slid down the jaws less than this during the hold [m]."""
    rewards: dict[str, float] = field(default_factory=lambda: {
        "success": 0.5, "collision": -0.1, "one_sided": -0.1, "no_grasp": -0.1})
    """Reward of each outcome (thesis eq. reward)."""
    sensor_noise: bool = True
    """False makes the sensors noise-free (tests)."""

    @property
    def attempt_s(self) -> float:
        """Simulated time of one attempt [s]."""
        return self.move_s + self.descend_s + self.close_s + self.lift_s + self.hold_s

    def validate(self) -> None:
        """Raises ValueError on an inconsistent configuration."""
        if not self.error_std_m >= 0 or not self.step_m > 0 or not self.max_offset_m > 0:
            raise ValueError("error_std_m must be >= 0, step_m and max_offset_m positive")
        for name in ("move_s", "descend_s", "close_s", "lift_s", "hold_s", "settle_s"):
            ticks = getattr(self, name) / self.tick_s
            if ticks < 1 or abs(ticks - round(ticks)) > 1e-9:
                raise ValueError(f"{name} must be a positive multiple of tick_s ({self.tick_s})")
        if round(self.move_s / self.tick_s) < 2:
            raise ValueError(f"move_s must be at least two ticks ({2 * self.tick_s} s)")
        if not self.madgwick_start_s < self.settle_s:
            raise ValueError("madgwick_start_s must be before the end of settle_s")
        if not self.hover_z_m > self.grasp_z_m:
            raise ValueError("hover_z_m must be above grasp_z_m")
        if set(self.rewards) != set(OUTCOMES):
            raise ValueError(f"rewards needs exactly the keys {OUTCOMES}")


# ---------------------------------------------------------------- pure functions


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion w-x-y-z."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def tilt_vector(q_WC: np.ndarray, R_WC_rest: np.ndarray) -> np.ndarray:
    """The chip's tilt away from its rest pose on the arm, as a rotation vector [rad].

    ``q_WC``: the Madgwick estimate (w-x-y-z; z-up Earth frame, any heading);
    ``R_WC_rest``: the chip's rest orientation from the arm's kinematics. The result
    rotates the predicted "up" direction onto the measured one, in the chip frame; it is
    heading-free (the IMU filter's heading is unobservable and drifts), so it has no
    component about the vertical.
    """
    up_measured = quat_to_matrix(q_WC)[2]  # = R_WCᵀ e_z
    up_rest = np.asarray(R_WC_rest)[2]
    axis = np.cross(up_rest, up_measured)
    s, c = np.linalg.norm(axis), float(up_rest @ up_measured)
    if s < 1e-12:
        return np.zeros(3)
    return axis / s * np.arctan2(s, c)


def classify_attempt(obs: np.ndarray, lifted_and_held: bool, guard_stopped: bool,
                     config: GraspConfig) -> str:
    """The reward branch of one attempt: success, collision, one_sided or no_grasp.

    Success is judged by the environment (``lifted_and_held``); the other branches by the
    sensors (``obs`` layout in the module docstring): exactly one barometer pressed is
    one-sided (a skin on the cuboid's edge: close but offset); else a tilt above the
    threshold or a guarded-descent stop (an effort departure) is a collision; else no
    grasp (nothing touched, or both pressed but the cuboid not held).
    """
    if lifted_and_held:
        return "success"
    pressed = obs[4:6] > 1.0 + config.pressure_rise
    if pressed.sum() == 1:
        return "one_sided"
    tilt = max(np.linalg.norm(obs[6:9]), np.linalg.norm(obs[9:12]))
    if guard_stopped or tilt > config.collision_tilt_rad:
        return "collision"
    return "no_grasp"


def terminal_reason(obs: np.ndarray, outcome: str, knocked_over: bool,
                    config: GraspConfig) -> str | None:
    """Why the episode ends after this attempt (None: it goes on)."""
    if outcome == "success":
        return "success"
    if np.any(obs[4:6] > 1.0 + config.excessive_rise):
        return "excessive_pressure"
    if max(np.linalg.norm(obs[6:9]), np.linalg.norm(obs[9:12])) > config.wrong_contact_tilt_rad:
        return "wrong_contact"
    if knocked_over:
        return "object_knocked_over"
    return None


# ---------------------------------------------------------------- the attempt sequencer


class GraspAttemptSequencer(LeafSystem):
    """Runs grasp attempts back to back; one attempt per ``config.attempt_s``.

    .. pydrake_system::

        name: GraspAttemptSequencer
        input_ports:
        - action
        - arm.efforts_Nm
        - module_left.barometer
        - module_right.barometer
        - q_WC
        - arm.state
        output_ports:
        - arm.q_cmd
        - gripper.q_cmd
        - observation
        - attempt_state

    The episode starts with ``settle_s`` still at home (home barometer reading); attempt k
    then occupies [S + k T, S + (k+1) T), S = ``settle_s``, T = ``config.attempt_s``. At the
    tick t = S + k T + ``tick_s`` it reads ``action`` (in [-1, 1]; clipped), moves the target
    ``y += step_m * a`` and solves the IK of the hover and grasp poses; then it runs the
    phases of the module docstring with a periodic update every ``tick_s``. Outputs are
    state: ``arm.q_cmd`` [4, rad] and ``gripper.q_cmd`` [1, m] for the scene,
    ``observation`` [14] as in the module docstring (latched at the grasp moment),
    ``attempt_state`` [y_target (m), attempts started, guard stopped (0/1)]. The sensors'
    latest samples there are those of the sensor block that ended 40 ms before it (50 ms
    blocks; the jaws' ramp ends with that block): in 12 seeded episodes of the defaults
    they differ from the next block's by 1–2 barometer counts on average (4 at most) and
    by at most 0.54° in orientation.

    With a policy that updates at t = k T (``LearnedPolicySystem`` with
    ``update_period_s = T``), attempt k uses the observation of attempt k − 1 (it is
    latched at S + (k−1) T + 0.54 s < k T and read at S + k T + ``tick_s``).
    Start an episode with :meth:`start_episode`. It never reads the object's pose.
    """

    def __init__(self, scene: Scene, config: GraspConfig) -> None:
        """Keeps the plant for the IK; declares ports, state and the periodic update."""
        super().__init__()
        config.validate()
        self.scene, self.config = scene, config
        self._arm = scene.instances[scene.scenario.arm.model]
        self._home_q = np.asarray(scene.scenario.arm.home_q_rad, dtype=float)
        c = config
        self.ticks = {name: round(getattr(c, f"{name}_s") / c.tick_s)
                      for name in ("move", "descend", "close", "lift", "hold")}
        self.ticks_per_attempt = sum(self.ticks.values())
        self.settle_ticks = round(c.settle_s / c.tick_s)
        self.x_target_m = float(c.object_xy_m[0])
        self._ik_cache: dict[tuple[float, float], np.ndarray] = {}
        self._action = self.DeclareVectorInputPort("action", 1)
        self._efforts = self.DeclareVectorInputPort("arm.efforts_Nm", 4)
        self._baro = [self.DeclareVectorInputPort(f"{m}.barometer", 3) for m in MODULES]
        self._q_wc = self.DeclareVectorInputPort("q_WC", 8)
        self._arm_state = self.DeclareVectorInputPort("arm.state", 12)
        plant = scene.plant
        self._fk_context = plant.CreateDefaultContext()
        self._rest_frames = [plant.GetFrameByName("skin_rest", scene.instances[m])
                             for m in MODULES]
        self._arm_cmd = self.DeclareDiscreteState(self._home_q.copy())
        self._grip_cmd = self.DeclareDiscreteState([GRIPPER_OPEN_M])
        self._obs = self.DeclareDiscreteState(np.r_[np.zeros(4), 1.0, 1.0, np.zeros(8)])
        # Internal (see the _Y_EST... indices): y_est, y_target, attempts started, guard
        # stop, home samples, home baro (2), q_from, q_hover, q_grasp, q_lift_from, eff_ref,
        # the last action.
        self._mem = self.DeclareDiscreteState(np.zeros(_MEM_SIZE))
        self.DeclareStateOutputPort("arm.q_cmd", self._arm_cmd)
        self.DeclareStateOutputPort("gripper.q_cmd", self._grip_cmd)
        self.DeclareStateOutputPort("observation", self._obs)
        self.DeclareVectorOutputPort("attempt_state", 3, self._calc_attempt_state,
                                     prerequisites_of_calc={self.xd_ticket()})
        self.DeclarePeriodicDiscreteUpdateEvent(c.tick_s, 0.0, self._update)

    # -- episode start

    def start_episode(self, root_context: Context, y_estimate_m: float,
                      nominal_efforts_Nm: np.ndarray) -> None:
        """Sets the sequencer state of a new episode in ``root_context``.

        The episode starts at time 0 (the env resets the time).
        """
        ctx = self.GetMyMutableContextFromRoot(root_context)
        mem = np.zeros(_MEM_SIZE)
        mem[_Y_EST] = mem[_Y_TARGET] = y_estimate_m
        mem[_Q_FROM:_Q_FROM + 4] = mem[_Q_HOVER:_Q_HOVER + 4] = self._home_q
        mem[_Q_GRASP:_Q_GRASP + 4] = self._home_q
        ctx.get_mutable_discrete_state(self._mem).SetFromVector(mem)
        ctx.get_mutable_discrete_state(self._arm_cmd).SetFromVector(self._home_q)
        ctx.get_mutable_discrete_state(self._grip_cmd).SetFromVector([GRIPPER_OPEN_M])
        ctx.get_mutable_discrete_state(self._obs).SetFromVector(
            np.r_[nominal_efforts_Nm, 1.0, 1.0, np.zeros(8)])

    def y_target(self, root_context: Context) -> float:
        """The current target along y [m]."""
        return float(self.GetMyContextFromRoot(root_context).get_discrete_state(
            self._mem).GetAtIndex(_Y_TARGET))

    def guard_stopped(self, root_context: Context) -> bool:
        """Whether the last attempt's descent was stopped by the effort guard."""
        return bool(self.GetMyContextFromRoot(root_context).get_discrete_state(
            self._mem).GetAtIndex(_GUARD) > 0.5)

    # -- outputs

    def _calc_attempt_state(self, context: Context, output: Any) -> None:
        mem = context.get_discrete_state(self._mem).value()
        output.SetFromVector([mem[_Y_TARGET], mem[_N], mem[_GUARD]])

    # -- kinematics

    def arm_q(self, y_m: float, z_m: float, q_seed: np.ndarray | None = None) -> np.ndarray:
        """Jaws-down IK [rad] for the end effector at (x_target, y_m, z_m) (cached, 0.1 mm)."""
        key = (round(y_m, 4), round(z_m, 4))
        if key not in self._ik_cache:
            p = np.array([self.x_target_m, key[0], key[1]])
            try:
                self._ik_cache[key] = solve_arm_ik(self.scene.plant, self._arm, p,
                                                   JAWS_DOWN_PITCH_RAD, q_seed=q_seed)
            except ValueError as err:  # a simulation failure for the env: truncate
                raise RuntimeError(f"GraspAttemptSequencer: {err}") from None
        return self._ik_cache[key]

    # -- the periodic update

    def _update(self, context: Context, state: Any) -> None:
        c, t = self.config, self.ticks
        n = round(context.get_time() / c.tick_s) - self.settle_ticks
        mem = context.get_discrete_state(self._mem).value().copy()
        if n < 0:
            baro = np.array([p.Eval(context)[1] for p in self._baro])
            if np.all(np.isfinite(baro)):  # the home reading: still, far above the cuboid
                k = mem[_HOME_N]
                mem[_HOME_BARO:_HOME_BARO + 2] = (mem[_HOME_BARO:_HOME_BARO + 2] * k + baro) / (k + 1)
                mem[_HOME_N] = k + 1
                state.get_mutable_vector(self._mem).SetFromVector(mem)
            return
        i = n % self.ticks_per_attempt
        cmd = np.r_[context.get_discrete_state(self._arm_cmd).value(),
                    context.get_discrete_state(self._grip_cmd).value()]
        # Phase p covers the updates i in [start_p, end_p); the command set at update i
        # holds for the tick after it, so a phase's last command is in place at its end.
        # Update 0 only waits: the action is read at update 1, a tick after the attempt's
        # start, when a policy updating at the attempt's start has published it.
        end_move = t["move"]
        end_descend = end_move + t["descend"]
        end_close = end_descend + t["close"]
        end_lift = end_close + t["lift"]
        baro = np.array([p.Eval(context)[1] for p in self._baro])
        if i == 1:
            self._start_attempt(context, mem, cmd)
        if i == 0:
            pass
        elif i < end_move:
            s = i / (t["move"] - 1)
            cmd[:4] = _lerp(mem[_Q_FROM:_Q_FROM + 4], mem[_Q_HOVER:_Q_HOVER + 4], s)
            cmd[4] = GRIPPER_OPEN_M
        elif i < end_descend:
            if i == end_move:  # the reference: at hover, before the descent
                mem[_EFF_REF:_EFF_REF + 4] = self._efforts.Eval(context)
            if mem[_GUARD] < 0.5:
                departure = np.abs(self._efforts.Eval(context) - mem[_EFF_REF:_EFF_REF + 4])
                if np.max(departure[1:3]) > c.guard_effort_Nm:
                    mem[_GUARD] = 1.0  # hold the command reached so far
                else:
                    s = (i - end_move + 1) / t["descend"]
                    cmd[:4] = _lerp(mem[_Q_HOVER:_Q_HOVER + 4], mem[_Q_GRASP:_Q_GRASP + 4], s)
        elif i < end_close:
            if mem[_GUARD] < 0.5:  # after a guarded stop the jaws stay open (no crushing)
                s = min(1.0, (i - end_descend + 1) / max(1, t["close"] - 5))  # ramp, then hold
                cmd[4] = GRIPPER_OPEN_M + (c.close_cmd_m - GRIPPER_OPEN_M) * s
            if i == end_close - 1:
                mem[_Q_LIFT:_Q_LIFT + 4] = cmd[:4]
                state.get_mutable_vector(self._obs).SetFromVector(
                    self._snapshot(context, mem, baro))
        elif i < end_lift:
            s = (i - end_close + 1) / t["lift"]
            cmd[:4] = _lerp(mem[_Q_LIFT:_Q_LIFT + 4], mem[_Q_HOVER:_Q_HOVER + 4], s)
        state.get_mutable_vector(self._mem).SetFromVector(mem)
        state.get_mutable_vector(self._arm_cmd).SetFromVector(cmd[:4])
        state.get_mutable_vector(self._grip_cmd).SetFromVector(cmd[4:5])

    def _start_attempt(self, context: Context, mem: np.ndarray, cmd: np.ndarray) -> None:
        c = self.config
        a = float(np.clip(np.nan_to_num(self._action.Eval(context)[0]), -1.0, 1.0))
        y = mem[_Y_TARGET] + c.step_m * a  # from the estimate at the first attempt
        y = float(np.clip(y, mem[_Y_EST] - c.max_offset_m, mem[_Y_EST] + c.max_offset_m))
        y = float(np.clip(y, -c.workspace_y_m, c.workspace_y_m))
        mem[_Y_TARGET] = y
        mem[_A_LAST] = a
        mem[_N] += 1
        mem[_GUARD] = 0.0
        mem[_Q_FROM:_Q_FROM + 4] = cmd[:4]
        q_hover = self.arm_q(y, c.hover_z_m, q_seed=self._home_q)
        mem[_Q_HOVER:_Q_HOVER + 4] = q_hover
        mem[_Q_GRASP:_Q_GRASP + 4] = self.arm_q(y, c.grasp_z_m, q_seed=q_hover)

    def _snapshot(self, context: Context, mem: np.ndarray, baro: np.ndarray) -> np.ndarray:
        home = mem[_HOME_BARO:_HOME_BARO + 2]
        level = np.where(home > 0, baro / np.where(home > 0, home, 1.0), 1.0)
        q_wc = self._q_wc.Eval(context)
        plant = self.scene.plant
        plant.SetPositions(self._fk_context, self._arm, self._arm_state.Eval(context)[:6])
        rot = [tilt_vector(q_wc[4 * m:4 * m + 4],
                           f.CalcPoseInWorld(self._fk_context).rotation().matrix())
               for m, f in enumerate(self._rest_frames)]
        offset = (mem[_Y_TARGET] - mem[_Y_EST]) / self.config.max_offset_m
        obs = np.r_[self._efforts.Eval(context), np.nan_to_num(level, nan=1.0), *rot,
                    mem[_A_LAST], offset]
        return np.nan_to_num(obs)


def _lerp(a: np.ndarray, b: np.ndarray, s: float) -> np.ndarray:
    """Smooth-step interpolation (zero velocity at both ends) from a (s = 0) to b (s = 1)."""
    return a + (b - a) * (s * s * (3.0 - 2.0 * s))


_Y_EST, _Y_TARGET, _N, _GUARD, _HOME_N = 0, 1, 2, 3, 4
_HOME_BARO = 5
_Q_FROM, _Q_HOVER, _Q_GRASP, _Q_LIFT, _EFF_REF = 7, 11, 15, 19, 23
_A_LAST = 27
_MEM_SIZE = 28


# ---------------------------------------------------------------- scene + task


@dataclass
class GraspSystems:
    """The grasp diagram and its parts."""

    diagram: Diagram
    scene: Scene
    sequencer: GraspAttemptSequencer


def build_grasp_diagram(config: GraspConfig, *, meshcat: Any = None, seed: int = 0,
                        policy: LeafSystem | None = None) -> GraspSystems:
    """The arm scene driven by a :class:`GraspAttemptSequencer`.

    Without ``policy`` the sequencer's ``action`` input is exported as ``action`` (the
    env fixes it); with a policy system (input ``observation``, output ``action``, e.g.
    ``LearnedPolicySystem``) the loop is closed inside the Diagram. Exports ``observation``,
    ``attempt_state`` and ``object.state``.
    """
    scenario = load_scenario(config.scene)
    scenario.madgwick.start_time_s = config.madgwick_start_s
    if not config.sensor_noise:
        scenario.tactile.noise_free = True
    scene = build_scene(scenario, meshcat=meshcat, seed=seed, source=config.scene)
    builder = DiagramBuilder()
    inner = builder.AddNamedSystem("scene", scene.diagram)
    seq = builder.AddNamedSystem("grasp_sequencer", GraspAttemptSequencer(scene, config))
    builder.Connect(seq.GetOutputPort("arm.q_cmd"), inner.GetInputPort("arm.q_cmd"))
    builder.Connect(seq.GetOutputPort("gripper.q_cmd"), inner.GetInputPort("gripper.q_cmd"))
    for name in ("arm.efforts_Nm", "q_WC", "arm.state", *(f"{m}.barometer" for m in MODULES)):
        builder.Connect(inner.GetOutputPort(name), seq.GetInputPort(name))
    if policy is None:
        builder.ExportInput(seq.GetInputPort("action"), "action")
    else:
        builder.AddNamedSystem("policy", policy)
        builder.Connect(seq.GetOutputPort("observation"), policy.GetInputPort("observation"))
        builder.Connect(policy.GetOutputPort("action"), seq.GetInputPort("action"))
    builder.ExportOutput(seq.GetOutputPort("observation"), "observation")
    builder.ExportOutput(seq.GetOutputPort("attempt_state"), "attempt_state")
    builder.ExportOutput(inner.GetOutputPort("object.state"), "object.state")
    builder.ExportOutput(inner.GetOutputPort("arm.efforts_Nm"), "arm.efforts_Nm")
    diagram = builder.Build()
    diagram.set_name("grasp_approach")
    return GraspSystems(diagram, scene, seq)


def nominal_efforts(scene: Scene, q_arm: np.ndarray) -> np.ndarray:
    """Joint efforts [N·m] that hold the arm still at ``q_arm`` against gravity."""
    plant = scene.plant
    ctx = plant.CreateDefaultContext()
    arm = scene.instances[scene.scenario.arm.model]
    q = plant.GetPositions(ctx, arm)
    q[:4] = q_arm
    plant.SetPositions(ctx, arm, q)
    tau = -plant.CalcGravityGeneralizedForces(ctx)
    return np.array([tau[plant.GetJointByName(f"joint{j}", arm).velocity_start()]
                     for j in range(1, 5)])


def start_episode(systems: GraspSystems, root_context: Context, config: GraspConfig,
                  np_random: np.random.Generator) -> dict[str, float]:
    """Places the arm at home and the cuboid, draws the estimate; returns the draws [m]."""
    scene, plant = systems.scene, systems.scene.plant
    x0, y0 = config.object_xy_m
    jitter = np_random.uniform(-1.0, 1.0, 2) * config.object_jitter_m
    x_true, y_true = x0 + jitter[0], y0 + jitter[1]
    error = float(np_random.normal(config.error_mean_m, config.error_std_m))
    seed = int(np_random.integers(0, 2**31 - 1))
    scene.set_seed(root_context, seed)  # Scene helpers take the outermost root context
    pc = scene.plant_context(root_context)
    body = plant.GetBodyByName("body", scene.instances[scene.scenario.object_model])
    z0 = plant.GetDefaultFloatingBaseBodyPose(body).translation()[2]
    plant.SetFreeBodyPose(pc, body, RigidTransform(RotationMatrix(), [x_true, y_true, z0]))
    systems.sequencer.start_episode(root_context, y_true + error,
                                    nominal_efforts(scene, scene.scenario.arm.home_q_rad))
    return {"y_true_m": y_true, "x_true_m": x_true, "y_estimate_m": y_true + error,
            "error_m": error, "z0_m": z0}


def object_judge(systems: GraspSystems, root_context: Context) -> tuple[np.ndarray, float, float]:
    """The environment's view: (cuboid position p_WO [m], its tilt [rad], EE height [m])."""
    state = systems.diagram.GetOutputPort("object.state").Eval(root_context)
    w, x, y, _ = state[:4] / np.linalg.norm(state[:4])
    tilt = float(np.arccos(np.clip(1.0 - 2.0 * (x * x + y * y), -1.0, 1.0)))
    pc = systems.scene.plant.GetMyContextFromRoot(root_context)
    ee_z = float(end_effector_pose(systems.scene.plant, pc).translation()[2])
    return np.asarray(state[4:7], dtype=float), tilt, ee_z


def run_attempt(systems: GraspSystems, simulator: Simulator, config: GraspConfig,
                attempts_done: int, z0_m: float) -> tuple[SimulatorStatus, dict[str, Any]]:
    """Simulates attempt number ``attempts_done`` (from 0) and judges it.

    The environment's judgement (true object state) is made at the end of the lift and
    at the end of the hold: lifted and held, knocked over. Returns the simulator status
    and the attempt's record (outcome, terminal reason, observation, judgement values).
    """
    c, context = config, simulator.get_mutable_context()
    t_end = c.settle_s + (attempts_done + 1) * c.attempt_s
    simulator.AdvanceTo(t_end - c.hold_s)
    p_lift, _, ee_lift = object_judge(systems, context)
    status = simulator.AdvanceTo(t_end)
    p_end, tilt, ee_end = object_judge(systems, context)
    rise = p_end[2] - z0_m
    slip = (ee_end - p_end[2]) - (ee_lift - p_lift[2])
    held = bool(rise >= c.lift_min_m and slip < c.slip_max_m)
    obs = np.asarray(systems.diagram.GetOutputPort("observation").Eval(context), dtype=float)
    outcome = classify_attempt(obs, held, systems.sequencer.guard_stopped(context), c)
    return status, {
        "outcome": outcome, "terminal": terminal_reason(obs, outcome, tilt > np.pi / 4, c),
        "lifted_and_held": held, "object_rise_m": float(rise), "object_slip_m": float(slip),
        "object_tilt_rad": tilt, "attempts": attempts_done + 1,
        "object_offset_m": float(p_end[1] - systems.sequencer.y_target(context)),
        "guard_stopped": systems.sequencer.guard_stopped(context),
    }


class GraspApproachTask(Task):
    """The chapter 3 task on :class:`~drake_tacto.envs.adapter.DrakeTaskEnv` (see module)."""

    def __init__(self, config: GraspConfig | None = None) -> None:
        """Validates ``config`` and defines the spaces."""
        self.config = config or GraspConfig()
        self.config.validate()
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        high = np.r_[np.full(4, 4.1), np.full(2, 4.0), np.full(6, np.pi),
                     np.ones(2)].astype(np.float32)
        low = np.r_[np.full(4, -4.1), np.zeros(2), np.full(6, -np.pi),
                    -np.ones(2)].astype(np.float32)
        self.observation_space = gym.spaces.Box(low, high, dtype=np.float32)
        self.systems: GraspSystems | None = None
        self._episode: dict[str, float] = {}
        self._last: dict[str, Any] = {}

    def build(self, rng: np.random.Generator) -> Diagram:
        """The grasp diagram (sensor noise seeded per episode in :meth:`reset`)."""
        self.systems = build_grasp_diagram(self.config)
        return self.systems.diagram

    def reset(self, simulator: Simulator, context: Context, np_random: np.random.Generator) -> None:
        """Arm home, cuboid placed, estimate drawn (all from ``np_random``)."""
        self._episode = start_episode(self.systems, context, self.config, np_random)
        self._last = {"outcome": None, "attempts": 0}
        self.systems.diagram.GetInputPort("action").FixValue(context, [0.0])

    def apply_action(self, simulator: Simulator, context: Context, action: Any) -> None:
        """Fixes the sequencer's action input (read at the next attempt's start)."""
        self.systems.diagram.GetInputPort("action").FixValue(
            context, np.asarray(action, dtype=float).reshape(1))

    def advance(self, simulator: Simulator, context: Context, action: Any,
                time_step_s: float) -> SimulatorStatus:
        """One attempt, judged by :func:`run_attempt`."""
        status, judged = run_attempt(self.systems, simulator, self.config,
                                     self._last["attempts"], self._episode["z0_m"])
        self._last = judged
        return status

    def observe(self, simulator: Simulator, context: Context) -> np.ndarray:
        """The sequencer's latched observation, clipped to the space."""
        obs = self.systems.diagram.GetOutputPort("observation").Eval(context)
        return np.clip(obs, self.observation_space.low, self.observation_space.high)

    def reward(self, simulator: Simulator, context: Context, action: Any) -> float:
        """The outcome's reward (thesis eq. reward)."""
        return float(self.config.rewards[self._last["outcome"]])

    def terminated(self, simulator: Simulator, context: Context) -> bool:
        """Success, excessive pressure or wrong contact."""
        return self._last.get("terminal") is not None

    def info(self, simulator: Simulator, context: Context) -> dict[str, Any]:
        """The draws of the episode, the attempt's judgement and each reward term."""
        info: dict[str, Any] = dict(self._episode)
        info["y_target_m"] = self.systems.sequencer.y_target(context)
        info.update(self._last)
        outcome = self._last.get("outcome")
        for name in OUTCOMES:
            info[f"reward_{name}"] = self.config.rewards[name] if outcome == name else 0.0
        info["is_success"] = outcome == "success"
        return info


class GraspApproachEnv(DrakeTaskEnv):
    """``drake_tacto/GraspApproach-v0``: the :class:`GraspApproachTask` as a gymnasium env.

    Keyword arguments are :class:`GraspConfig` fields (or ``config=GraspConfig(...)``).
    """

    def __init__(self, config: GraspConfig | None = None, render_mode: str | None = None,
                 **overrides: Any) -> None:
        """Builds the scene once; one ``step`` is one attempt (``attempt_s`` simulated)."""
        config = replace(config or GraspConfig(), **overrides)
        super().__init__(GraspApproachTask(config), time_step_s=config.attempt_s,
                         render_mode=render_mode)
