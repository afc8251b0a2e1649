"""The trained Q-network inside the scene's Diagram, and an HTML replay of an extraction.

Diagram: the peg scene (``build_scene``) + :class:`ExtractionController` (observation from the
arm's joints and the two modules; the chosen move → gravity-compensated ``arm.q_cmd`` through
IK) + the foundation's :class:`~drake_tacto.systems.policy.LearnedPolicySystem` wrapping the
SB3 DQN (argmax of the Q-network)::

    scene ──arm.state, <m>.barometer, q_WC──▶ controller ──observation──▶ policy
      ▲                                          │  ▲                        │
      └──────────────── arm.q_cmd ───────────────┘  └──────── action ────────┘

Timing: the policy updates at t = k·T (T = the env's ``step_time_s``) from the observation of
that instant; the controller applies its action one plant tick later, so each move lasts T as
in the env. The episode starts from the env's reset state (copied into the Diagram's context).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from pydrake.geometry import Meshcat
from pydrake.math import RotationMatrix
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import BasicVector, Context, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ConstantVectorSource

from drake_tacto.builder import build_scene
from drake_tacto.envs.extract import (
    MODULES,
    OBS_SIZE,
    PegExtractionTask,
    make_peg_extraction_env,
    placed_scenario,
    unwrap_task,
)
from drake_tacto.io import write_atomically
from drake_tacto.learning.extract_motion import (
    ArmCommander,
    EndEffectorTarget,
    MotionConfig,
    apply_action,
    target_from_pose,
)
from drake_tacto.systems.madgwick import quaternion_delta
from drake_tacto.systems.policy import LearnedPolicySystem

# Discrete state layout of the controller.
_QCMD, _QIK, _TGT, _QPREV = slice(0, 4), slice(4, 8), slice(8, 12), slice(12, 20)
_STATE = 20


class ExtractionController(LeafSystem):
    """Observation of the extraction env and the moves of its action set, as a Drake system.

    .. pydrake_system::

        name: ExtractionController
        input_ports:
        - arm.state
        - module_left.barometer
        - module_right.barometer
        - q_WC
        - action
        output_ports:
        - observation
        - arm.q_cmd

    - ``arm.state`` (12): arm and jaw positions [rad, m] and velocities.
    - ``<m>.barometer`` (3): [t s, counts, kPa]; ``q_WC`` (8): both modules' Madgwick
      quaternions; ``action`` (1): the move index (as a float).
    - ``observation`` (15): exactly the env's observation (see drake_tacto.envs.extract).
    - ``arm.q_cmd`` (4): the gravity-compensated joint command [rad].

    A periodic update every ``step_time_s`` (offset ``offset_s``) applies ``action`` to the
    commanded target and stores the module quaternions as the next ΔQ reference.
    """

    def __init__(self, *, commander: ArmCommander, motion: MotionConfig, step_time_s: float,
                 offset_s: float, reference: dict[str, Any]) -> None:
        super().__init__()
        self.commander, self.motion = commander, motion
        self.ref = reference
        self._arm = self.DeclareVectorInputPort("arm.state", 12)
        self._baro = [self.DeclareVectorInputPort(f"{m}.barometer", 3) for m in MODULES]
        self._q = self.DeclareVectorInputPort("q_WC", 4 * len(MODULES))
        self._action = self.DeclareVectorInputPort("action", 1)
        self._state = self.DeclareDiscreteState(_STATE)
        self.DeclareVectorOutputPort("observation", OBS_SIZE, self._calc_observation)
        self.DeclareVectorOutputPort(
            "arm.q_cmd", 4, lambda c, o: o.SetFromVector(c.get_discrete_state(self._state)
                                                         .value()[_QCMD]),
            prerequisites_of_calc={self.discrete_state_ticket(self._state)})
        self.DeclarePeriodicDiscreteUpdateEvent(step_time_s, offset_s, self._update)

    def initial_state(self, task: PegExtractionTask) -> np.ndarray:
        """The state that continues the env's episode of ``task`` right after its reset."""
        x = np.zeros(_STATE)
        x[_QCMD] = self.commander.command(task.q_ik)
        x[_QIK] = task.q_ik
        x[_TGT] = [*task.target.p_WE, task.target.pitch_rad]
        x[_QPREV] = task._q_prev
        return x

    def _calc_observation(self, context: Context, output: BasicVector) -> None:
        x = context.get_discrete_state(self._state).value()
        ref = self.ref
        X_WE = self.commander.pose(self._arm.Eval(context)[:4])
        tgt = target_from_pose(X_WE, self.commander.p_WJ)
        counts = np.array([p.Eval(context)[1] for p in self._baro])
        pressure = np.nan_to_num((counts - ref["zero_counts"]) / ref["pressure_scale"])
        q = self._q.Eval(context)
        dq = [quaternion_delta(q[4 * i:4 * i + 4], x[_QPREV][4 * i:4 * i + 4])
              for i in range(len(MODULES))]
        R_WA0 = RotationMatrix.MakeZRotation(ref["yaw0"])
        dp_cm = 100.0 * R_WA0.inverse().multiply(X_WE.translation() - ref["p_WE0"])
        dyaw = (tgt.heading_rad(self.commander.p_WJ) - ref["yaw0"] + math.pi) % (2 * math.pi)
        obs = np.concatenate([dp_cm, [tgt.pitch_rad - ref["pitch0"], dyaw - math.pi],
                              pressure, *dq])
        output.SetFromVector(np.clip(obs, ref["low"], ref["high"]))

    def _update(self, context: Context, discrete_state: Any) -> None:
        x = context.get_discrete_state(self._state).value().copy()
        action = int(round(float(self._action.Eval(context)[0])))
        target = EndEffectorTarget(x[_TGT][:3].copy(), float(x[_TGT][3]))
        new = apply_action(target, action, self.commander.p_WJ, self.motion)
        try:
            q = self.commander.solve(new, q_seed=x[_QIK])
            x[_QIK], x[_TGT] = q, [*new.p_WE, new.pitch_rad]
            x[_QCMD] = self.commander.command(q)
        except ValueError:
            pass  # out of reach: the target stays (as in the env)
        x[_QPREV] = self._q.Eval(context)
        discrete_state.get_mutable_vector(self._state).SetFromVector(x)


def build_deployed(model: Any, peg: str, *, orientation_deg: float = 0.0, seed: int = 0,
                   meshcat: Meshcat | None = None) -> tuple[Simulator, dict[str, Any]]:
    """The scene's Diagram driven by ``model`` (SB3 DQN), starting from the env's reset state.

    Returns the simulator (context set, not initialised) and handles: ``task`` (the env's
    task, for the peg geometry), ``scene``, ``controller``, ``policy``, ``diagram``.
    """
    env = make_peg_extraction_env(peg=peg, orientation_deg=orientation_deg)
    task = unwrap_task(env)
    env.reset(seed=int(seed))
    cfg = task.config
    scene = build_scene(placed_scenario(peg, orientation_deg), meshcat=meshcat,
                        seed=task.sensor_seed)
    builder = DiagramBuilder()
    inner = builder.AddNamedSystem("scene", scene.diagram)
    arm = scene.plant.GetModelInstanceByName("arm")
    commander = ArmCommander(scene.plant, arm, payload_kg=task.built.commander.payload_kg)
    space = task.observation_space
    reference = {"p_WE0": task.p_WE0, "yaw0": task.yaw0, "pitch0": task.pitch0,
                 "zero_counts": task.zero_counts, "pressure_scale": cfg.pressure_scale_counts,
                 "low": space.low, "high": space.high}
    t0 = task.built.simulator.get_context().get_time()
    controller = builder.AddNamedSystem("extraction_controller", ExtractionController(
        commander=commander, motion=cfg.motion, step_time_s=cfg.step_time_s,
        offset_s=scene.scenario.time_step_s, reference=reference))
    policy = builder.AddNamedSystem("q_network", LearnedPolicySystem.from_sb3(
        model, update_period_s=cfg.step_time_s))
    builder.Connect(inner.GetOutputPort("arm.state"), controller.GetInputPort("arm.state"))
    for m in MODULES:
        builder.Connect(inner.GetOutputPort(f"{m}.barometer"),
                        controller.GetInputPort(f"{m}.barometer"))
    builder.Connect(inner.GetOutputPort("q_WC"), controller.GetInputPort("q_WC"))
    builder.Connect(controller.GetOutputPort("observation"), policy.GetInputPort("observation"))
    builder.Connect(policy.GetOutputPort("action"), controller.GetInputPort("action"))
    builder.Connect(controller.GetOutputPort("arm.q_cmd"), inner.GetInputPort("arm.q_cmd"))
    env_ctx = task.built.simulator.get_context()
    jaw = task.built.scene.diagram.GetInputPort("gripper.q_cmd").Eval(env_ctx)
    grip = builder.AddNamedSystem("gripper_command", ConstantVectorSource(jaw))
    builder.Connect(grip.get_output_port(), inner.GetInputPort("gripper.q_cmd"))
    diagram = builder.Build()
    diagram.set_name(f"peg_{peg}_deployed")
    simulator = Simulator(diagram)
    ctx = simulator.get_mutable_context()
    ctx.SetTime(t0)
    sub = diagram.GetMutableSubsystemContext(scene.diagram, ctx)
    sub.SetDiscreteState(env_ctx.get_discrete_state())
    for i in range(env_ctx.num_abstract_states()):
        sub.get_mutable_abstract_state(i).SetFrom(env_ctx.get_abstract_state(i))
    scene.set_seed(ctx, task.sensor_seed)
    controller.GetMyMutableContextFromRoot(ctx).get_mutable_discrete_state(0).SetFromVector(
        controller.initial_state(task))
    return simulator, {"task": task, "scene": scene, "controller": controller,
                       "policy": policy, "diagram": diagram, "t0": t0}


def run_deployed(simulator: Simulator, handles: dict[str, Any], *, max_steps: int = 40
                 ) -> dict[str, Any]:
    """Simulate until the peg is out or ``max_steps`` moves passed; returns the outcome."""
    task: PegExtractionTask = handles["task"]
    scene = handles["scene"]
    ctx = simulator.get_mutable_context()
    step = task.config.step_time_s
    simulator.Initialize()
    t0 = handles["t0"]
    height = -1.0
    for k in range(1, max_steps + 1):
        simulator.AdvanceTo(t0 + k * step)
        X_WP = scene.plant.EvalBodyPoseInWorld(scene.plant_context(ctx),
                                               scene.plant.GetBodyByName("peg"))
        height = task.spec.lowest_shank_point_m(task.built.X_WH.inverse() @ X_WP)
        if height >= task.config.success_margin_m:
            return {"success": True, "steps": k, "peg_height_m": height}
    return {"success": False, "steps": max_steps, "peg_height_m": height}


def replay_html(model: Any, peg: str, out: str | Path, *, orientation_deg: float = 0.0,
                seed: int = 0, max_steps: int = 40) -> Path:
    """Record the deployed Diagram extracting ``peg`` as a self-contained HTML page."""
    meshcat = Meshcat()
    simulator, handles = build_deployed(model, peg, orientation_deg=orientation_deg, seed=seed,
                                        meshcat=meshcat)
    meshcat.StartRecording(frames_per_second=30.0, set_visualizations_while_recording=False)
    outcome = run_deployed(simulator, handles, max_steps=max_steps)
    meshcat.StopRecording()
    meshcat.PublishRecording()
    print(f"peg {peg}: {'extracted' if outcome['success'] else 'not extracted'} after "
          f"{outcome['steps']} moves")
    return write_atomically(out, meshcat.StaticHtml())
