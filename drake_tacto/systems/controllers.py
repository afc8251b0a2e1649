"""Controllers of the scenes, all C++ systems in the inner loop.

- Arm joint-position control: the plant's built-in PD (``drake:controller_gains``, implicit in
  SAP) with the XM430's stall torque as effort limit and its back-EMF as joint damping (the
  torque-speed line: no faster than the no-load speed); the jaws use the same PD with the
  gripping force as effort limit, so "close" is a position target past contact that
  saturates at the force limit.
- The underactuated gripper: one tendon per finger; tension (clipped to its limit) maps to
  proximal and distal joint torques through the tendon's moment arms.
- The operator: a hand that turns a held object in yaw through a torsional bushing.
"""

from __future__ import annotations

import math

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import (
    FixedOffsetFrame,
    Joint,
    JointActuator,
    JointActuatorIndex,
    LinearBushingRollPitchYaw,
    ModelInstanceIndex,
    PdControllerGains,
    RevoluteJoint,
    SpatialInertia,
    UnitInertia,
)
from pydrake.systems.framework import (
    Context,
    DiagramBuilder,
    InputPort,
    InputPortIndex,
    LeafSystem,
    OutputPort,
)
from pydrake.systems.primitives import Adder, MatrixGain, Multiplexer, PortSwitch, Saturation

from drake_tacto.scene import OperatorConfig, UnderactuatedGripperConfig
from drake_tacto.systems.blocks import BlockLayout

ARM_JOINTS = ("joint1", "joint2", "joint3", "joint4")
JAW_JOINTS = ("gripper_left_joint", "gripper_right_joint")


def _actuators(plant: MultibodyPlant, instance: ModelInstanceIndex) -> list[JointActuator]:
    """The instance's actuators in actuator (input-port) order (works before Finalize())."""
    actuators = [plant.get_joint_actuator(JointActuatorIndex(i))
                 for i in range(plant.num_actuators())]
    return [a for a in actuators if a.model_instance() == instance]


def actuated_joint_names(plant: MultibodyPlant, instance: ModelInstanceIndex) -> list[str]:
    """Joint names of the instance's actuators, in actuator (input-port) order."""
    return [a.joint().name() for a in _actuators(plant, instance)]


def set_jaw_force_limit(plant: MultibodyPlant, instance: ModelInstanceIndex,
                        force_N: float) -> None:
    """Set the jaws' effort limit (the gripping force limit) [N], before Finalize()."""
    for actuator in _actuators(plant, instance):
        if actuator.joint().name() in JAW_JOINTS:
            actuator.set_effort_limit(float(force_N))


def add_arm_position_control(builder: DiagramBuilder, plant: MultibodyPlant,
                             instance: ModelInstanceIndex,
                             ) -> tuple[InputPort, InputPort, OutputPort, OutputPort]:
    """Commanded positions → the plant's desired-state port of the arm instance.

    Returns (arm q_cmd input [4, rad], gripper q_cmd input [1, m: both jaws mirror it],
    arm joint efforts output [4, N·m], jaw forces output [2, N]).
    """
    names = actuated_joint_names(plant, instance)
    sources = list(ARM_JOINTS) + ["gripper"]
    n = len(names)
    gain = np.zeros((2 * n, 5))
    for row, name in enumerate(names):
        col = 4 if name in JAW_JOINTS else sources.index(name)
        gain[row, col] = 1.0  # desired velocities stay zero: the PD damps motion
    mux = builder.AddNamedSystem("arm.command_mux", Multiplexer([4, 1]))
    to_state = builder.AddNamedSystem("arm.desired_state", MatrixGain(gain))
    builder.Connect(mux.get_output_port(), to_state.get_input_port())
    builder.Connect(to_state.get_output_port(), plant.get_desired_state_input_port(instance))
    # Joint efforts as the servo's current reads them: the drive's torque less the motor's
    # back-EMF torque b·v (the joint damping, see open_manipulator_x.sdf).
    nq, nv = plant.num_positions(instance), plant.num_velocities(instance)
    efforts = np.zeros((4, n + nq + nv))
    forces = np.zeros((2, n))
    for col, name in enumerate(names):
        if name in ARM_JOINTS:
            row = ARM_JOINTS.index(name)
            joint = plant.GetJointByName(name, instance)
            efforts[row, col] = 1.0
            efforts[row, n + nq + _velocity_in_instance(plant, instance, joint)] = \
                -joint.default_damping()
        elif name in JAW_JOINTS:
            forces[JAW_JOINTS.index(name), col] = 1.0
    drive = builder.AddNamedSystem("arm.efforts_mux", Multiplexer([n, nq + nv]))
    builder.Connect(plant.get_net_actuation_output_port(instance), drive.get_input_port(0))
    builder.Connect(plant.get_state_output_port(instance), drive.get_input_port(1))
    eff = builder.AddNamedSystem("arm.efforts", MatrixGain(efforts))
    builder.Connect(drive.get_output_port(), eff.get_input_port())
    jaw = builder.AddNamedSystem("gripper.forces", MatrixGain(forces))
    builder.Connect(plant.get_net_actuation_output_port(instance), jaw.get_input_port())
    return mux.get_input_port(0), mux.get_input_port(1), eff.get_output_port(), jaw.get_output_port()


def _velocity_in_instance(plant: MultibodyPlant, instance: ModelInstanceIndex,
                          joint: Joint) -> int:
    """Index of a one-dof joint's velocity within its instance's velocities (after Finalize())."""
    one_hot = np.zeros(plant.num_velocities())
    one_hot[joint.velocity_start()] = 1.0
    return int(np.argmax(plant.GetVelocitiesFromArray(instance, one_hot)))


def add_tendon_drive(builder: DiagramBuilder, plant: MultibodyPlant,
                     instance: ModelInstanceIndex, config: UnderactuatedGripperConfig,
                     ) -> InputPort:
    """Tendon tensions [N] (left, right finger) → joint torques of the underactuated gripper."""
    names = actuated_joint_names(plant, instance)
    gain = np.zeros((len(names), 2))
    for row, name in enumerate(names):
        finger = 0 if name.startswith("left") else 1
        gain[row, finger] = config.r_distal_m if "distal" in name else config.r_proximal_m
    clip = builder.AddNamedSystem(
        "gripper.tension_limit", Saturation(np.zeros(2), np.full(2, config.tension_limit_N)))
    drive = builder.AddNamedSystem("gripper.tendons", MatrixGain(gain))
    builder.Connect(clip.get_output_port(), drive.get_input_port())
    builder.Connect(drive.get_output_port(), plant.get_actuation_input_port(instance))
    return clip.get_input_port()


def tendon_excursion_matrix(plant: MultibodyPlant, instance: ModelInstanceIndex,
                            config: UnderactuatedGripperConfig) -> np.ndarray:
    """(2, nq) tendon moment arms [m]: row f times the instance's positions q [rad] gives
    finger f's tendon excursion s [m] (how much tendon closing the finger has pulled in)."""
    # The instance's positions in plant order (GetPositions(context, instance) keeps it).
    starts = sorted(plant.get_joint(j).position_start() + k
                    for j in plant.GetJointIndices(instance)
                    for k in range(plant.get_joint(j).num_positions()))
    R = np.zeros((2, len(starts)))
    for actuator in _actuators(plant, instance):
        joint = actuator.joint()
        finger = 0 if joint.name().startswith("left") else 1
        r = config.r_distal_m if "distal" in joint.name() else config.r_proximal_m
        R[finger, starts.index(joint.position_start())] = r
    return R


def add_operator_hand(plant: MultibodyPlant, object_instance: ModelInstanceIndex,
                      config: OperatorConfig) -> ModelInstanceIndex:
    """Add the operator's hand and its grip on the object (before Finalize()).

    The hand turns about a vertical axis through the object's default position offset by
    ``axis_offset_m`` (a person rarely turns an object exactly about its own axis): a
    revolute joint ``operator::yaw`` whose PD actuator follows the commanded yaw [rad]. The
    grip is a linear bushing between the hand and the object, stiff in yaw and compliant in
    translation, so the gripper, not the operator, holds the object up.
    """
    body = plant.GetBodyByName(config.body, object_instance)
    X_WO = plant.GetDefaultFloatingBaseBodyPose(body)
    X_OJ = RigidTransform([*config.axis_offset_m, 0.0])
    hand_instance = plant.AddModelInstance("operator")
    # A person's hand and forearm: heavy next to the grip's explicit (bushing) damping.
    hand = plant.AddRigidBody("hand", hand_instance, SpatialInertia(
        0.5, np.zeros(3), UnitInertia.SolidCylinder(0.05, 0.1, [0.0, 0.0, 1.0])))
    axis = plant.AddFrame(FixedOffsetFrame("axis", plant.world_frame(), X_WO @ X_OJ,
                                           hand_instance))
    joint = plant.AddJoint(RevoluteJoint("yaw", axis, hand.body_frame(), [0.0, 0.0, 1.0]))
    plant.AddJointActuator("yaw", joint).set_controller_gains(PdControllerGains(p=200.0, d=4.0))
    grip = plant.AddFrame(FixedOffsetFrame("grip", hand.body_frame(), X_OJ.inverse(),
                                           hand_instance))
    k_t, c_t = config.torsion_stiffness_Nm_rad, config.torsion_damping_Nms_rad
    k_f, c_f = config.force_stiffness_N_m, config.force_damping_Ns_m
    plant.AddForceElement(LinearBushingRollPitchYaw(
        grip, body.body_frame(),
        [0.0, 0.0, k_t], [0.0, 0.0, c_t], [k_f, k_f, k_f], [c_f, c_f, c_f]))
    return hand_instance


def add_operator_command(builder: DiagramBuilder, plant: MultibodyPlant,
                         hand_instance: ModelInstanceIndex) -> InputPort:
    """Commanded operator yaw [rad] → the hand's desired state (zero desired rate)."""
    to_state = builder.AddNamedSystem("operator.desired_state", MatrixGain(np.array([[1.0], [0.0]])))
    builder.Connect(to_state.get_output_port(), plant.get_desired_state_input_port(hand_instance))
    return to_state.get_input_port()


#: The inputs of the port switch that ``connect_grasp_controller`` puts before the tendons:
#: the loop's tension command, and the held tendons' spring-damper law.
TENDON_FREE, TENDON_HELD = InputPortIndex(1), InputPortIndex(2)


class PressureGraspController(LeafSystem):
    """Grasp-force control of the underactuated gripper on module pressure.

    .. pydrake_system::

        name: PressureGraspController
        input_ports:
        - baro_samples
        - gripper_state (with tendon_stiffness_N_m)
        output_ports:
        - tension_N
        - spool_tension_N (with tendon_stiffness_N_m)
        - tendon_mode (with tendon_stiffness_N_m)

    From ``close_time_s`` each finger's tendon tension [N] follows an integral law on the
    mean pressure rise [kPa] of that finger's modules over their baselines (the mean reading
    before ``close_time_s``, and at least one sample each): tension grows until the rise reaches ``target_rise_kPa`` and
    then holds the grasp force there (the thesis used a fuzzy controller on pressure and
    micro-vibration; an integral pressure loop gives the same stable grasp). One update per
    sensor period. With ``hold_from_s`` the loop stops at that time: without
    ``tendon_stiffness_N_m`` each tension stays where the loop left it (an actuator holding
    its torque); with it, the servo holds its spool where it is and the tendon stretches, so
    that ``T = T_hold - k (s - s_hold) - c ds/dt`` with the tendon excursion
    ``s = r_p q_p + r_d q_d`` [m] of each finger (``gripper_state``: the gripper instance's
    positions and velocities, read at the hold). The law itself runs in C++ primitives:
    connect the controller with :func:`connect_grasp_controller`.
    """

    def __init__(self, *, baro_layout: BlockLayout, fingers: list[int], update_period_s: float,
                 close_time_s: float = 0.2, target_rise_kPa: float = 3.0,
                 gain_N_per_kPa_s: float = 40.0, approach_rate_N_s: float = 20.0,
                 tension_limit_N: float = 40.0, hold_from_s: float | None = None,
                 tendon_stiffness_N_m: float | None = None,
                 tendon_damping_Ns_m: float = 0.0,
                 excursion_m_per_rad: np.ndarray | None = None) -> None:
        """``excursion_m_per_rad``: (2, n_joints) tendon moment arms [m] of each finger at
        each joint of ``gripper_state`` (the tendon drive's gain, transposed); needed with
        ``tendon_stiffness_N_m`` [N/m]."""
        super().__init__()
        if len(fingers) != baro_layout.n_modules:
            raise ValueError("fingers needs one finger index (0 or 1) per module")
        if hold_from_s is not None and hold_from_s <= close_time_s:
            raise ValueError(f"hold_from_s={hold_from_s} must come after close_time_s="
                             f"{close_time_s}")
        if tendon_stiffness_N_m is not None:
            if hold_from_s is None:
                raise ValueError("tendon_stiffness_N_m acts on the held grasp: set hold_from_s")
            if not (math.isfinite(tendon_stiffness_N_m) and tendon_stiffness_N_m > 0):
                raise ValueError(f"tendon_stiffness_N_m={tendon_stiffness_N_m} must be > 0")
            if not (math.isfinite(tendon_damping_Ns_m) and tendon_damping_Ns_m >= 0):
                raise ValueError(f"tendon_damping_Ns_m={tendon_damping_Ns_m} must be >= 0")
            if excursion_m_per_rad is None or np.shape(excursion_m_per_rad)[0] != 2:
                raise ValueError("tendon_stiffness_N_m needs excursion_m_per_rad, shape "
                                 "(2, n_joints)")
        self._hold = math.inf if hold_from_s is None else float(hold_from_s)
        self._layout = baro_layout
        self._fingers = np.asarray(fingers)
        self._close, self._target = close_time_s, target_rise_kPa
        self._gain, self._approach = gain_N_per_kPa_s, approach_rate_N_s
        self._limit, self._dt = tension_limit_N, update_period_s
        self._k, self._c = tendon_stiffness_N_m, tendon_damping_Ns_m
        n = baro_layout.n_modules
        self.DeclareVectorInputPort("baro_samples", baro_layout.size)
        # State: tension (2), baseline sum (n), baseline count (n), then with a tendon
        # stiffness: excursion at the hold (2), held flag (1).
        extra = 3 if self._k is not None else 0
        self._state = self.DeclareDiscreteState(np.zeros(2 + 2 * n + extra))
        self.DeclarePeriodicDiscreteUpdateEvent(update_period_s, 0.0, self._update)
        state = {self.discrete_state_ticket(self._state)}
        self.DeclareVectorOutputPort(
            "tension_N", 2, lambda c, o: o.SetFromVector(c.get_discrete_state(0).value()[:2]),
            prerequisites_of_calc=state)
        self._R = np.zeros((2, 0))
        if self._k is None:
            return
        self._R = np.asarray(excursion_m_per_rad, dtype=float)
        self._q_port = self.DeclareVectorInputPort("gripper_state", 2 * self._R.shape[1])
        # Once held: the tension at the spool's hold for zero excursion, T_hold + k s_hold.
        self.DeclareVectorOutputPort(
            "spool_tension_N", 2, lambda c, o: o.SetFromVector(
                c.get_discrete_state(0).value()[:2]
                + self._k * c.get_discrete_state(0).value()[-3:-1]),
            prerequisites_of_calc=state)
        self.DeclareAbstractOutputPort(
            "tendon_mode", lambda: AbstractValue.Make(TENDON_FREE), self._calc_mode,
            prerequisites_of_calc=state)

    @property
    def tendon_stiffness_N_m(self) -> float | None:
        """The held tendons' stiffness [N/m]; None: the tensions are held."""
        return self._k

    @property
    def tendon_damping_Ns_m(self) -> float:
        """The held tendons' damping [N·s/m]."""
        return self._c

    @property
    def excursion_m_per_rad(self) -> np.ndarray:
        """(2, n_joints) tendon moment arms [m] (see ``tendon_excursion_matrix``); (2, 0)
        without a tendon stiffness."""
        return self._R.copy()

    def _calc_mode(self, context: Context, value: AbstractValue) -> None:
        held = context.get_discrete_state(self._state).value()[-1] > 0.5
        value.set_value(TENDON_HELD if held else TENDON_FREE)

    def _excursion_m(self, context: Context) -> np.ndarray:
        q = self._q_port.Eval(context)[: self._R.shape[1]]
        return self._R @ q

    def _update(self, context: Context, discrete_state: object) -> None:
        if context.get_time() >= self._hold:
            if self._k is not None and context.get_discrete_state(self._state).value()[-1] < 0.5:
                x = context.get_discrete_state(self._state).value().copy()
                x[-3:-1] = self._excursion_m(context)
                x[-1] = 1.0
                discrete_state.get_mutable_vector(self._state).SetFromVector(x)
            return  # otherwise the discrete state keeps its value
        x = context.get_discrete_state(self._state).value().copy()
        n = self._layout.n_modules
        counts, data = self._layout.unpack(self.get_input_port(0).Eval(context))
        kpa = np.array([data[m, : counts[m], 2].mean() if counts[m] else np.nan
                        for m in range(n)])
        base_sum, base_n = x[2:2 + n], x[2 + n:2 + 2 * n]
        # Closing waits for a baseline sample of every module, however early close_time_s is.
        if context.get_time() < self._close or not np.all(base_n > 0):
            ok = np.isfinite(kpa)
            base_sum[ok] += kpa[ok]
            base_n[ok] += 1
        else:
            rise = kpa - base_sum / np.maximum(base_n, 1)
            for finger in (0, 1):
                r = rise[self._fingers == finger]
                r = r[np.isfinite(r)]
                err = self._target - (r.mean() if r.size else 0.0)
                # Fast approach while nothing touches, integral control once in contact.
                step = self._approach if err > 0.8 * self._target else self._gain * err
                x[finger] = np.clip(x[finger] + step * self._dt, 0.0, self._limit)
        discrete_state.get_mutable_vector(self._state).SetFromVector(x)


def connect_grasp_controller(builder: DiagramBuilder, grasp: PressureGraspController, *,
                             baro_samples: OutputPort, tension_input: InputPort,
                             gripper_state: OutputPort | None = None) -> OutputPort:
    """Wire ``grasp`` from the scene's barometer blocks to its tendon input; returns the port
    that drives the tendons [N].

    With a tendon stiffness the held tendons' law ``T_hold - k (s - s_hold) - c ds/dt``
    runs in C++ primitives (a gain on the gripper's state, an adder and a port switch that
    the controller flips at the hold), so that the plant's steps call no Python.
    """
    builder.Connect(baro_samples, grasp.get_input_port(0))
    if grasp.tendon_stiffness_N_m is None:
        out = grasp.GetOutputPort("tension_N")
    else:
        if gripper_state is None:
            raise ValueError("a grasp controller with a tendon stiffness needs gripper_state")
        builder.Connect(gripper_state, grasp.GetInputPort("gripper_state"))
        R, name = grasp.excursion_m_per_rad, grasp.get_name()
        spring = builder.AddNamedSystem(f"{name}.tendon_spring", MatrixGain(
            -np.hstack([grasp.tendon_stiffness_N_m * R, grasp.tendon_damping_Ns_m * R])))
        builder.Connect(gripper_state, spring.get_input_port())
        total = builder.AddNamedSystem(f"{name}.tendon_sum", Adder(2, 2))
        builder.Connect(grasp.GetOutputPort("spool_tension_N"), total.get_input_port(0))
        builder.Connect(spring.get_output_port(), total.get_input_port(1))
        switch = builder.AddNamedSystem(f"{name}.tendon_switch", PortSwitch(2))
        free, held = switch.DeclareInputPort("free"), switch.DeclareInputPort("held")
        assert (free.get_index(), held.get_index()) == (TENDON_FREE, TENDON_HELD)
        builder.Connect(grasp.GetOutputPort("tension_N"), free)
        builder.Connect(total.get_output_port(), held)
        builder.Connect(grasp.GetOutputPort("tendon_mode"), switch.get_port_selector_input_port())
        out = switch.get_output_port()
    builder.Connect(out, tension_input)
    return out
