"""Controllers in the real Diagram: the pressure-feedback grasp closes whenever it starts; the
arm's drives follow the XM430's torque-speed line."""

import numpy as np
import pytest
from conftest import scenario
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput, TrajectorySource
from pydrake.trajectories import PiecewisePolynomial

from drake_tacto.builder import build_scene
from drake_tacto.scene import InputProfile
from drake_tacto.simulate import build_driven_diagram
from drake_tacto.systems.controllers import (
    PressureGraspController,
    connect_grasp_controller,
    tendon_excursion_matrix,
)


def _grasp_tensions(yaw_rad, duration_s, rises=None, states=None, **controller):
    """The gripper closing on the cylinder under pressure feedback while the operator follows
    ``yaw_rad`` (a trajectory [rad]); the tensions [N] every 10 ms. ``rises``, a dict, gets
    each module's pressure rise [kPa] at the end; ``states``, a list, gets the gripper's
    (R, positions and velocities every 10 ms)."""
    s = scenario("gripper_cylinder", noise_free=True)
    scene = build_scene(s)
    builder = DiagramBuilder()
    inner = builder.AddSystem(scene.diagram)
    bank = scene.sensors
    R = tendon_excursion_matrix(scene.plant, scene.plant.GetModelInstanceByName("gripper"),
                                s.underactuated_gripper)
    tendon = controller.get("tendon_stiffness_N_m") is not None
    if tendon:
        controller["excursion_m_per_rad"] = R
    grasp = builder.AddSystem(PressureGraspController(
        baro_layout=bank.baro_layout, fingers=[0, 0, 1, 1],
        update_period_s=bank.update_period_s, **controller))
    tensions = connect_grasp_controller(
        builder, grasp, baro_samples=inner.GetOutputPort("baro_samples"),
        tension_input=inner.GetInputPort("gripper.tension_N"),
        gripper_state=inner.GetOutputPort("gripper.state"))
    builder.Connect(builder.AddSystem(TrajectorySource(yaw_rad)).get_output_port(),
                    inner.GetInputPort("operator.yaw_rad"))
    log = LogVectorOutput(tensions, builder, 0.01)
    q_log = LogVectorOutput(inner.GetOutputPort("gripper.state"), builder, 0.01)
    sim = Simulator(builder.Build())
    sim.AdvanceTo(duration_s)
    if states is not None:
        states.extend([R, q_log.FindLog(sim.get_context()).data()])
    if rises is not None:
        rises.update({m: inner.GetOutputPort(f"{m}.barometer").Eval(
            inner.GetMyContextFromRoot(sim.get_context()))[2] - s.tactile.barometer.baseline_kPa
            for m in s.modules})
    result = log.FindLog(sim.get_context())
    return result.sample_times(), result.data()


@pytest.mark.parametrize("close_time_s", [0.0, 0.2])
def test_pressure_grasp_closes_even_before_the_first_barometer_block(close_time_s):
    still = PiecewisePolynomial(np.zeros((1, 1)))
    rises = {}
    t, tension = _grasp_tensions(still, 1.2, rises, close_time_s=close_time_s)
    # Both fingers pull: the grasp closed on the cylinder, regardless of the start time ...
    assert np.all(tension[:, -1] > 1.0), tension[:, -1]
    # ... and the loop settled each finger at its target rise, every module loaded.
    for finger in ("left", "right"):
        mine = [r for m, r in rises.items() if m.startswith(f"module_{finger}")]
        assert np.mean(mine) == pytest.approx(3.0, abs=0.3) and min(mine) > 0.5, rises
    assert np.ptp(tension[:, t > 1.0], axis=1).max() < 0.5  # steady


def _grasp_tensions_while_turning(hold_from_s):
    """Tensions [N] every 10 ms while the operator turns the held cylinder from 0.5 s."""
    turn = PiecewisePolynomial.FirstOrderHold([0.0, 0.5, 0.9, 1.2], [[0.0, 0.0, 0.3, 0.3]])
    return _grasp_tensions(turn, 1.2, hold_from_s=hold_from_s)


def test_pressure_grasp_holds_its_tensions_from_hold_time():
    t, held = _grasp_tensions_while_turning(hold_from_s=0.5)
    _, regulated = _grasp_tensions_while_turning(hold_from_s=None)
    late = t > 0.51
    assert np.all(held[:, late] > 1.0)  # the grasp had closed before the hold
    assert np.ptp(held[:, late], axis=1).max() == 0.0
    # Without the hold the loop re-balances the turned grasp.
    assert np.ptp(regulated[:, late], axis=1).max() > 0.5, np.ptp(regulated[:, late], axis=1)
    with pytest.raises(ValueError, match="hold_from_s"):
        PressureGraspController(baro_layout=build_scene(scenario("gripper_cylinder")).sensors
                                .baro_layout, fingers=[0, 0, 1, 1], update_period_s=0.0025,
                                close_time_s=0.2, hold_from_s=0.1)


def test_held_tendon_is_a_spring_from_the_servos_spool():
    turn = PiecewisePolynomial.FirstOrderHold([0.0, 0.5, 0.9, 1.2], [[0.0, 0.0, 0.3, 0.3]])
    k, c = 50000.0, 100.0
    states = []
    t, tension = _grasp_tensions(turn, 1.2, states=states, hold_from_s=0.5,
                                 tendon_stiffness_N_m=k, tendon_damping_Ns_m=c)
    R, x = states
    nq = R.shape[1]
    s_m, sdot_m_s = R @ x[:nq], R @ x[nq:]  # each finger's tendon excursion and its rate
    late = t > 0.52
    # The turn moves the fingers, and the tendons answer: closing slackens, opening stretches,
    # as a spring-damper from the spool's hold, sample by sample.
    assert np.ptp(tension[:, late], axis=1).min() > 0.3, np.ptp(tension[:, late], axis=1)
    assert np.all(tension[:, late] > 1.0)
    dT = tension[:, late] - tension[:, late][:, :1]
    expected = (-k * (s_m[:, late] - s_m[:, late][:, :1])
                - c * (sdot_m_s[:, late] - sdot_m_s[:, late][:, :1]))
    np.testing.assert_allclose(dT, expected, atol=1e-6)
    layout = build_scene(scenario("gripper_cylinder")).sensors.baro_layout
    with pytest.raises(ValueError, match="hold_from_s"):
        PressureGraspController(baro_layout=layout, fingers=[0, 0, 1, 1],
                                update_period_s=0.0025, tendon_stiffness_N_m=k,
                                excursion_m_per_rad=R)
    with pytest.raises(ValueError, match="excursion_m_per_rad"):
        PressureGraspController(baro_layout=layout, fingers=[0, 0, 1, 1],
                                update_period_s=0.0025, hold_from_s=0.5,
                                tendon_stiffness_N_m=k)
    with pytest.raises(ValueError, match="tendon_stiffness_N_m"):
        PressureGraspController(baro_layout=layout, fingers=[0, 0, 1, 1],
                                update_period_s=0.0025, hold_from_s=0.5,
                                tendon_stiffness_N_m=-1.0, excursion_m_per_rad=R)


def _arm_step(q_step_rad: np.ndarray, duration_s: float):
    """The arm scene without its object, commanded a step from home at 0.05 s.

    Returns (arm joint speeds [rad/s], arm efforts [N·m]) every 2 ms.
    """
    s = scenario("arm_cuboid")
    s.directives = [d for d in s.directives if d.add_model is None or d.add_model.name != "cuboid"]
    s.object_model = ""
    home = np.array(s.arm.home_q_rad)
    s.profiles = [InputProfile(port="arm.q_cmd", t_s=[0.0, 0.05, 0.051, duration_s],
                               values=[home.tolist(), home.tolist(),
                                       (home + q_step_rad).tolist(), (home + q_step_rad).tolist()])]
    diagram, scene = build_driven_diagram(s, sensors=False)
    sim = Simulator(diagram)
    context = sim.get_context()
    speeds, efforts = [], []
    for t in np.arange(0.002, duration_s, 0.002):
        sim.AdvanceTo(t)
        speeds.append(diagram.GetOutputPort("arm.state").Eval(context)[6:10])
        efforts.append(diagram.GetOutputPort("arm.efforts_Nm").Eval(context))
    return np.array(speeds), np.array(efforts)


def test_arm_joints_follow_the_xm430_torque_speed_line():
    # A 2.5 rad step of the base joint (about z: no gravity load) saturates its drive.
    speeds, efforts = _arm_step(np.array([2.5, 0.0, 0.0, 0.0]), 1.0)
    w1, tau1 = speeds[:, 0], efforts[:, 0]
    # Never above the stall torque, never faster than the no-load speed (4.1 N·m, 4.8 rad/s),
    # and it does get there: the drive is the limit, not the position loop.
    assert np.abs(efforts).max() <= 4.1 + 1e-3
    assert 4.7 < w1.max() <= 4.8 + 1e-3
    # On the DC motor's line while saturated: torque = 4.1 N·m − (4.1 / 4.8 N·m·s/rad) ω.
    saturated = (w1 > 0.5) & (np.cumsum(w1 > 4.7) == 0)
    assert saturated.sum() >= 3
    np.testing.assert_allclose(tau1[saturated] + 4.1 / 4.8 * w1[saturated], 4.1, atol=2e-3)
    # The step is reached and held, the other joints hardly disturbed.
    assert abs(w1[-1]) < 0.05
    assert np.abs(speeds[:, 1:]).max() < 0.5
