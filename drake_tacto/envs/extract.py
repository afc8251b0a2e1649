"""``drake_tacto/PegExtraction-v0``: pull a peg out of its hole with tactile feedback (thesis ch. 4).

A thin :class:`~drake_tacto.envs.adapter.Task` on the foundation's gym adapter, over the scene
``diagrams/peg_<peg>.yaml`` (the OpenMANIPULATOR-X with a tactile module on each jaw).

Starting state
    The peg sits in its hole; the arm holds its head between the two modules (jaws
    ``squeeze_m`` past contact, about 2.7 N of grip, held by friction only); the scene runs
    ``settle_s`` so that the grip and the sensors settle before the first observation.
    Each reset draws, from the env's ``np_random``, the modules' sensor seed (noise, clocks,
    calibration) and an error of up to ``grasp_jitter_m`` (1 mm) in the grasp point along
    the jaw faces and in height: a seeded reset repeats its episode, no two seeds share one.

Hole placement (``orientation_deg`` φ, the thesis' 0°, 45°, 90°, 135°)
    vertical, slanted: the hole stays ``PegSpec.hole_x_m`` in front of the base and turns by
    φ about its vertical axis (at 0° the slanted channel leans toward the arm, so it is
    pulled out away from the base; at 45° diagonally, at 90° sideways, at 135° diagonally
    toward the base).
    curved: a 4-DoF arm cannot roll, so it can follow a curved channel only when the bend
    plane contains its base axis: the hole turns by φ *and* moves to azimuth φ on the circle
    about joint 1's axis through its 0° place (``hole_x_m`` from the base). The channel seen
    from the arm is the same; the joint angles, the absolute pose and the world-frame ΔQ
    differ.

Actions: Discrete(8), the moves of :mod:`drake_tacto.learning.extract_motion` (x±, z±,
pitch±, yaw±), each held for ``step_time_s`` of simulated time.

Observation (float32, 15; all from the arm's joint sensors and the two modules):

=====  ==========================================================================
index  meaning
=====  ==========================================================================
0–2    end-effector displacement since the start, in the start's heading frame A
       (x forward, y left, z up) [cm]
3      pitch change since the start [rad]
4      heading (yaw) change since the start [rad]
5–6    pressure of module_left, module_right: barometer counts above the module's
       zero-load counts, divided by 400 (the thesis' 0–400 → 0–1 scaling)
7–10   ΔQ of module_left = q_WC(t) ⊗ q_WC(t − 1)⁻¹ over the last step (w, x, y, z)
11–14  ΔQ of module_right
=====  ==========================================================================

Reward (the thesis' equation), per step:
    (c) +1 when the peg is out (its lowest shank corner ``success_margin_m`` above the mouth,
        judged from the peg's state);
    (a) −0.5 when a module's pressure moved more than ``pressure_threshold`` (scaled units)
        from its value at the start (the peg rubbing or jamming against the walls);
    (b) otherwise ``height_reward`` · clip(Δz_E / step_m, −1, 1): the change of the measured
        end-effector height over the step.
    The step on which the peg slips out of the grip (``lost``, which ends the episode) takes
    ``lost_reward`` (−0.5, branch (a)'s value) instead of (a)/(b): losing the peg is the
    worst contact failure there is, and the thesis ends its episodes on wrong contact with a
    penalty. Without it a grip lost after a few upward moves scored their height reward and
    nothing else, above every honest extraction that rubbed on its way out.
Each term is reported in ``info``.

Termination: the peg is out (success), or it slipped ``lost_m`` out of the grip (``lost``).
Truncation: ``max_episode_steps`` (40 at registration); a simulation failure truncates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from pydrake.common.schema import Transform
from pydrake.geometry import Meshcat
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Context

from drake_tacto import DIAGRAMS_DIR
from drake_tacto.builder import Scene, build_scene
from drake_tacto.envs.adapter import DrakeTaskEnv, Task, make_task_env
from drake_tacto.kinematics import end_effector_pose
from drake_tacto.learning.extract_motion import (
    ACTIONS,
    P_L1J_M,
    ArmCommander,
    EndEffectorTarget,
    MotionConfig,
    apply_action,
    target_from_pose,
)
from drake_tacto.learning.extract_pegs import PegSpec, peg_spec
from drake_tacto.scene import Scenario, load_scenario
from drake_tacto.systems.madgwick import quaternion_delta
from drake_tacto.systems.tactile import whole_steps

ORIENTATIONS_DEG: tuple[float, ...] = (0.0, 45.0, 90.0, 135.0)
"""The thesis' hole orientations [deg]."""
MODULES = ("module_left", "module_right")
OBS_SIZE = 15
#: E sits this far above the mouth in the grasp [m] (the jaw tips 4 mm above the hole).
GRASP_HEIGHT_M = 0.005


@dataclass
class ExtractionConfig:
    """Settings of the extraction task (units in the names)."""

    peg: str = "vertical"
    """vertical, slanted or curved."""
    orientation_deg: float | None = 0.0
    """Hole orientation φ [deg]; None draws one of ``ORIENTATIONS_DEG`` per episode."""
    step_time_s: float = 0.1
    """Simulated time per action [s]; a whole number of the scene's sensor blocks."""
    settle_s: float = 0.2
    """Simulated time the grasp settles at reset [s]; a whole number of sensor blocks."""
    motion: MotionConfig = field(default_factory=MotionConfig)
    squeeze_m: float = 0.0014
    """Jaw command past contact [m] (jaw PD 2000 N/m: about 2.7 N of grip)."""
    pressure_scale_counts: float = 400.0
    """Barometer counts that map to pressure 1 (the thesis divides by 400)."""
    pressure_threshold: float = 0.05
    """Pressure change [scaled units] above which a step is penalised (≈ 1.3 N)."""
    height_reward: float = 0.1
    """Reward of a full ``step_m`` rise of the end effector."""
    success_margin_m: float = 0.002
    """Height of the peg's lowest shank corner above the mouth that counts as out [m]."""
    lost_m: float = 0.008
    """Slip of the peg in the grip that ends the episode [m]."""
    lost_reward: float = -0.5
    """Reward of the step that loses the peg (branch (a)'s value; see the module docstring)."""
    sensor_seed: int | None = None
    """Seed of the modules' noise, clocks and calibration; ``None``: each episode draws its
    own from the env's ``np_random`` (so a seeded reset repeats an episode, and no two
    episodes share their sensor noise)."""
    grasp_jitter_m: float = 0.001
    """Half-width of the uniform error of the grasp point [m], drawn per episode, along the
    jaw faces (horizontal, away from the base) and in height: the arm never grasps the
    seated peg twice at the same spot. 0 grasps at the nominal point every time."""


@dataclass
class _Built:
    """One built scene (per orientation) and its handles."""

    orientation_deg: float
    scene: Scene
    simulator: Simulator
    commander: ArmCommander
    X_WH: RigidTransform
    surface_offset_m: float
    """Distance of a module's contact surface from E's x axis at jaw position 0 [m]."""


def hole_pose(spec: PegSpec, orientation_deg: float, z_m: float,
              p_WJ: np.ndarray | None = None) -> RigidTransform:
    """X_WH of the hole at orientation φ (see the module docstring); ``z_m``: mouth height;
    ``p_WJ``: a point on the arm's joint-1 axis [m] (default: the arm at the origin)."""
    phi = math.radians(orientation_deg)
    r = spec.hole_x_m
    if spec.shape == "curved":  # on the circle about joint 1's axis through (r, 0)
        J = P_L1J_M if p_WJ is None else np.asarray(p_WJ)
        p = [J[0] + (r - J[0]) * math.cos(phi), J[1] + (r - J[0]) * math.sin(phi), z_m]
    else:
        p = [r, 0.0, z_m]
    # Turn by φ: at φ = 0 the channel descends toward −x of H = −x of W, i.e. toward the arm.
    return RigidTransform(RotationMatrix.MakeZRotation(phi), p)


def _welded_pose(scenario: Scenario, frame: str, source: str) -> RigidTransform:
    """X_WF of a frame at the end of a chain of the scene's welds back to the world."""
    welds = {d.add_weld.child: d.add_weld for d in scenario.directives if d.add_weld is not None}
    X = RigidTransform()
    while frame != "world":
        if frame not in welds:
            raise ValueError(f"{source}: frame {frame} is not welded to the world")
        weld = welds[frame]
        X_PC = weld.X_PC.GetDeterministicValue() if weld.X_PC is not None else RigidTransform()
        X, frame = X_PC @ X, weld.parent
    return X


def placed_scenario(peg: str, orientation_deg: float) -> Scenario:
    """diagrams/peg_<peg>.yaml with the hole (and the seated peg) at orientation φ."""
    scenario = load_scenario(DIAGRAMS_DIR / f"peg_{peg}.yaml")
    spec = peg_spec(peg)
    p_WJ = _welded_pose(scenario, "arm::link1", f"peg_{peg}.yaml").multiply(P_L1J_M)
    for d in scenario.directives:
        if d.add_weld is not None and d.add_weld.child == "hole::base":
            z = d.add_weld.X_PC.translation[2]
            X = hole_pose(spec, orientation_deg, float(z), p_WJ)
            d.add_weld.X_PC = Transform(X)
        if d.add_model is not None and d.add_model.name == "peg":
            d.add_model.default_free_body_pose = {"peg": Transform(X)}
    return scenario


def _check_whole_blocks(config: ExtractionConfig) -> None:
    """Steps and the settling must end on sensor blocks: the observation reads the latest
    samples and orientations, which advance one ``tactile.update_period_s`` block at a time."""
    source = f"peg_{config.peg}.yaml"
    period = load_scenario(DIAGRAMS_DIR / source).tactile.update_period_s
    for key in ("step_time_s", "settle_s"):
        if not whole_steps(getattr(config, key), period):
            raise ValueError(f"ExtractionConfig.{key} ({getattr(config, key)} s) must be a "
                             f"whole number of sensor blocks ({source}: "
                             f"tactile.update_period_s = {period} s)")


class PegExtractionTask(Task):
    """The task behind ``drake_tacto/PegExtraction-v0`` (see the module docstring)."""

    def __init__(self, config: ExtractionConfig | None = None, *,
                 meshcat: Meshcat | None = None) -> None:
        """Stores the settings and defines the spaces; scenes are built on demand."""
        self.config = config or ExtractionConfig()
        self.spec = peg_spec(self.config.peg)
        _check_whole_blocks(self.config)
        self.meshcat = meshcat
        self.action_space = gym.spaces.Discrete(len(ACTIONS))
        high = np.array([20.0] * 3 + [math.pi] * 2 + [3.0] * 2 + [1.0] * 8, dtype=np.float32)
        low = -high
        low[5:7] = -1.0
        self.observation_space = gym.spaces.Box(low, high, dtype=np.float32)
        self._cache: dict[float, _Built] = {}
        self.zero_counts = np.zeros(len(MODULES))
        self.built: _Built | None = None
        self.target: EndEffectorTarget | None = None
        self._reset_state()

    # ----------------------------------------------------------------- building
    def build(self, rng: np.random.Generator) -> Simulator:
        """The simulator of this episode's orientation (cached per orientation)."""
        phi = self.config.orientation_deg
        if phi is None:
            phi = float(ORIENTATIONS_DEG[int(rng.integers(len(ORIENTATIONS_DEG)))])
        return self.build_for(phi).simulator

    def build_for(self, orientation_deg: float) -> _Built:
        """Build (or take from the cache) the scene at orientation φ and make it current."""
        phi = float(orientation_deg)
        if phi not in self._cache:
            self._cache[phi] = self._build(phi)
        self.built = self._cache[phi]
        return self.built

    def _build(self, phi: float) -> _Built:
        scenario = placed_scenario(self.config.peg, phi)
        scene = build_scene(scenario, meshcat=self.meshcat, seed=self.config.sensor_seed or 0,
                            source=f"peg_{self.config.peg}.yaml")
        plant = scene.plant
        arm = plant.GetModelInstanceByName("arm")
        payload = plant.GetBodyByName("peg").default_mass() + sum(
            plant.GetBodyByName("skin", plant.GetModelInstanceByName(m)).default_mass()
            for m in MODULES)
        commander = ArmCommander(plant, arm, payload_kg=payload)
        ctx = plant.CreateDefaultContext()
        X_WH = plant.GetFrameByName("base", plant.GetModelInstanceByName("hole")).CalcPoseInWorld(ctx)
        simulator = Simulator(scene.diagram)
        return _Built(phi, scene, simulator, commander, X_WH, _surface_offset(plant, scene.scene_graph, arm))

    # ----------------------------------------------------------------- episode
    def _reset_state(self) -> None:
        self.sensor_seed = self.config.sensor_seed or 0
        """This episode's sensor seed."""
        self.grasp_error_m = (0.0, 0.0)
        """This episode's grasp-point error (along the jaw faces, up) [m]."""
        self._meas: dict[str, Any] = {}
        self._meas_time = -1.0
        self._q_prev: np.ndarray | None = None
        self._z_prev = 0.0
        self._ik_failed = False
        self._last_terms: dict[str, float] = {}

    def grasp_target(self, error_m: tuple[float, float] = (0.0, 0.0)) -> EndEffectorTarget:
        """The commanded end-effector target that holds the seated peg; ``error_m``: the
        grasp point's error (along the jaw faces away from the base, up) [m]."""
        p_WE = self.built.X_WH.multiply([0.0, 0.0, GRASP_HEIGHT_M])
        radial = np.array([p_WE[0], p_WE[1], 0.0]) / math.hypot(p_WE[0], p_WE[1])
        p_WE = p_WE + error_m[0] * radial + np.array([0.0, 0.0, error_m[1]])
        return EndEffectorTarget(p_WE, math.pi / 2)

    def reset(self, simulator: Simulator, context: Context,
              np_random: np.random.Generator) -> None:
        """Seat the peg, close the jaws on its head, settle for ``settle_s``."""
        self._reset_state()
        b = self.built
        scene, plant = b.scene, b.scene.plant
        pc = scene.plant_context(context)
        seed = self.config.sensor_seed
        self.sensor_seed = int(np_random.integers(2**31)) if seed is None else int(seed)
        scene.set_seed(context, self.sensor_seed)
        jitter = self.config.grasp_jitter_m
        self.grasp_error_m = (float(np_random.uniform(-jitter, jitter)),
                              float(np_random.uniform(-jitter, jitter)))
        self.target = self.grasp_target(self.grasp_error_m)
        self.q_ik = b.commander.solve(self.target)
        contact = self.spec.head_radius_m - b.surface_offset_m
        arm = b.commander.arm
        q = plant.GetPositions(pc, arm)
        q[:4] = self.q_ik
        q[4:6] = contact + 0.0003
        plant.SetPositions(pc, arm, q)
        plant.SetVelocities(pc, arm, np.zeros(plant.num_velocities(arm)))
        scene.place_skins(context)
        peg = plant.GetBodyByName("peg")
        plant.SetFreeBodyPose(pc, peg, b.X_WH)
        diagram = scene.diagram
        diagram.GetInputPort("gripper.q_cmd").FixValue(context, [contact - self.config.squeeze_m])
        diagram.GetInputPort("arm.q_cmd").FixValue(context, b.commander.command(self.q_ik))
        simulator.Initialize()
        simulator.AdvanceTo(context.get_time() + self.config.settle_s)
        self.zero_counts = self._zero_counts(context)
        m = self._measure(context, force=True)
        self.p_WE0 = m["X_WE"].translation().copy()
        self.yaw0 = m["yaw"]
        self.pitch0 = m["pitch"]
        self.pressure0 = m["pressure"].copy()
        self.X_EP0 = m["X_WE"].inverse() @ m["X_WP"]
        self._z_prev = self.p_WE0[2]
        self._q_prev = m["q_WC"].copy()

    def _zero_counts(self, context: Context) -> np.ndarray:
        """Each module's barometer counts at zero load: its calibration baseline.

        The sensor seed of a reset draws a new pair of modules (baselines among their
        constants), and the pressure is read against their baselines as a calibration
        measures them: unloaded, before the grasp (the real rig zeroes its modules at
        power-up). The mean of a few hundred unloaded samples would give the same counts to
        a fraction of one (noise 1.3 counts per sample); the jaws are closed on the peg
        from the first instant here, so the env takes the calibration's value directly.
        """
        sensors = self.built.scene.sensors
        baro = sensors.config.barometer
        params = sensors.module_params(self.sensor_seed)
        lo, hi = baro.range_kPa
        return np.round((params.baro_baseline - lo) / (hi - lo) * (2 ** baro.bits - 1))

    # ----------------------------------------------------------------- stepping
    def apply_action(self, simulator: Simulator, context: Context, action: Any) -> None:
        """Move the commanded end-effector target; an unreachable target is not moved."""
        b = self.built
        new = apply_action(self.target, int(action), b.commander.p_WJ, self.config.motion)
        try:
            q = b.commander.solve(new, q_seed=self.q_ik)
        except ValueError:
            self._ik_failed = True
            return
        self._ik_failed = False
        self.target, self.q_ik = new, q
        b.scene.diagram.GetInputPort("arm.q_cmd").FixValue(context, b.commander.command(q))

    def advance(self, simulator: Simulator, context: Context, action: Any,
                time_step_s: float) -> Any:
        """Advance one step; remember the pre-step references for ΔQ and Δz."""
        m = self._measure(context)
        self._q_prev = m["q_WC"].copy()
        self._z_prev = float(m["X_WE"].translation()[2])
        return simulator.AdvanceTo(context.get_time() + time_step_s)

    def _measure(self, context: Context, force: bool = False) -> dict[str, Any]:
        t = context.get_time()
        if not force and t == self._meas_time:
            return self._meas
        scene = self.built.scene
        plant, diagram = scene.plant, scene.diagram
        pc = scene.plant_context(context)
        X_WE = end_effector_pose(plant, pc)
        tgt = target_from_pose(X_WE, self.built.commander.p_WJ)
        counts = np.array([diagram.GetOutputPort(f"{m}.barometer").Eval(context)[1]
                           for m in MODULES])
        pressure = (counts - self.zero_counts) / self.config.pressure_scale_counts
        q_WC = np.concatenate([diagram.GetOutputPort(f"{m}.q_WC").Eval(context) for m in MODULES])
        X_WP = plant.EvalBodyPoseInWorld(pc, plant.GetBodyByName("peg"))
        self._meas = {"X_WE": X_WE, "yaw": tgt.heading_rad(self.built.commander.p_WJ),
                      "pitch": tgt.pitch_rad, "pressure": np.nan_to_num(pressure),
                      "q_WC": q_WC, "X_WP": X_WP}
        self._meas_time = t
        return self._meas

    def observe(self, simulator: Simulator, context: Context) -> np.ndarray:
        """The 15 observations of the module docstring."""
        m = self._measure(context)
        R_WA0 = RotationMatrix.MakeZRotation(self.yaw0)
        dp_cm = 100.0 * R_WA0.inverse().multiply(m["X_WE"].translation() - self.p_WE0)
        dq = [quaternion_delta(m["q_WC"][4 * i:4 * i + 4], self._q_prev[4 * i:4 * i + 4])
              for i in range(len(MODULES))]
        obs = np.concatenate([dp_cm, [m["pitch"] - self.pitch0,
                                      _wrap(m["yaw"] - self.yaw0)], m["pressure"], *dq])
        return np.clip(obs, self.observation_space.low, self.observation_space.high)

    # ----------------------------------------------------------------- outcome
    def peg_height_m(self, context: Context) -> float:
        """Height of the peg's lowest shank corner above the mouth [m] (≥ 0: out)."""
        X_HP = self.built.X_WH.inverse() @ self._measure(context)["X_WP"]
        return self.spec.lowest_shank_point_m(X_HP)

    def slip_m(self, context: Context) -> float:
        """Displacement of the peg in the grip since the start [m]."""
        m = self._measure(context)
        X_EP = m["X_WE"].inverse() @ m["X_WP"]
        return float(np.linalg.norm(X_EP.translation() - self.X_EP0.translation()))

    def reward_terms(self, context: Context) -> dict[str, float]:
        """The reward's branch values for the current state (see the module docstring)."""
        m = self._measure(context)
        dz = float(m["X_WE"].translation()[2]) - self._z_prev
        success = self.peg_height_m(context) >= self.config.success_margin_m
        lost = self.slip_m(context) > self.config.lost_m
        return reward_terms(success=success, pressure=m["pressure"], pressure0=self.pressure0,
                            dz_m=dz, config=self.config, lost=lost)

    def reward(self, simulator: Simulator, context: Context, action: Any) -> float:
        """+1 out, ``lost_reward`` lost, −0.5 rubbing, else the height term."""
        self._last_terms = self.reward_terms(context)
        return self._last_terms["reward"]

    def terminated(self, simulator: Simulator, context: Context) -> bool:
        """Out, or slipped out of the grip."""
        return bool(self.peg_height_m(context) >= self.config.success_margin_m
                    or self.slip_m(context) > self.config.lost_m)

    def info(self, simulator: Simulator, context: Context) -> dict[str, Any]:
        """Peg height and slip [m], pressures, orientation, IK failure, reward terms."""
        m = self._measure(context)
        height = self.peg_height_m(context)
        return {"peg_height_m": height, "slip_m": self.slip_m(context),
                "success": bool(height >= self.config.success_margin_m),
                "lost": bool(self.slip_m(context) > self.config.lost_m),
                "pressure": m["pressure"].tolist(), "orientation_deg": self.built.orientation_deg,
                "ik_failed": self._ik_failed, "t_s": context.get_time(), **self._last_terms}


def reward_terms(*, success: bool, pressure: np.ndarray, pressure0: np.ndarray, dz_m: float,
                 config: ExtractionConfig, lost: bool = False) -> dict[str, float]:
    """The thesis' reward and its terms.

    Args:
        success: the peg is out.
        pressure: the modules' scaled pressures now; ``pressure0`` at the episode start.
        dz_m: change of the end-effector height over the step [m].
        config: thresholds and scales.
        lost: the peg slipped out of the grip on this step.

    Returns ``reward`` (+1 if success; else ``lost_reward`` if lost; else −0.5 if a
    pressure moved more than ``pressure_threshold``; else ``height``), and ``success``,
    ``pressure_change``, ``rubbing``, ``height``.
    """
    change = float(np.max(np.abs(np.asarray(pressure) - np.asarray(pressure0))))
    rubbing = change > config.pressure_threshold
    height = config.height_reward * float(np.clip(dz_m / config.motion.step_m, -1.0, 1.0))
    reward = 1.0 if success else (config.lost_reward if lost else (-0.5 if rubbing else height))
    return {"reward": reward, "success": float(success), "pressure_change": change,
            "rubbing": float(rubbing), "height": height}


def _surface_offset(plant, scene_graph, arm) -> float:  # noqa: ANN001
    """Distance of module_left's skin surface from E's x axis with the jaws at 0 [m]."""
    ctx = plant.CreateDefaultContext()
    q = plant.GetPositions(ctx, arm)
    q[4:6] = 0.0
    plant.SetPositions(ctx, arm, q)
    X_WE = end_effector_pose(plant, ctx)
    rest = plant.GetFrameByName("skin_rest", plant.GetModelInstanceByName(MODULES[0]))
    skin = plant.GetBodyByName("skin", plant.GetModelInstanceByName(MODULES[0]))
    (geometry,) = plant.GetCollisionGeometriesForBody(skin)
    half = 0.5 * scene_graph.model_inspector().GetShape(geometry).height()  # box z size
    p_ES = X_WE.inverse().multiply(rest.CalcPoseInWorld(ctx).multiply([0.0, 0.0, half]))
    return float(np.hypot(p_ES[1], p_ES[2]))


def _wrap(angle: float) -> float:
    return float((angle + math.pi) % (2 * math.pi) - math.pi)


def make_peg_extraction_env(*, peg: str = "vertical", orientation_deg: float | None = 0.0,
                            max_episode_steps: int | None = None, meshcat: Meshcat | None = None,
                            render_mode: str | None = None, **config: Any) -> gym.Env:
    """The extraction env (``config``: fields of :class:`ExtractionConfig`).

    Registered as ``drake_tacto/PegExtraction-v0`` with ``max_episode_steps=40``.
    """
    cfg = ExtractionConfig(peg=peg, orientation_deg=orientation_deg, **config)
    task = PegExtractionTask(cfg, meshcat=meshcat)
    return make_task_env(task, max_episode_steps=max_episode_steps,
                         time_step_s=cfg.step_time_s,
                         rebuild_on_reset=orientation_deg is None, render_mode=render_mode)


def unwrap_task(env: gym.Env) -> PegExtractionTask:
    """The task inside an extraction env (through gymnasium wrappers)."""
    inner = env.unwrapped
    if not isinstance(inner, DrakeTaskEnv) or not isinstance(inner.task, PegExtractionTask):
        raise ValueError(f"not a PegExtraction env: {env}")
    return inner.task
