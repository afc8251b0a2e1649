"""Controllers in the real Diagram: the pressure-feedback grasp closes whenever it starts; the
arm's drives follow the XM430's torque-speed line."""

import numpy as np
import pytest
from conftest import scenario
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from drake_tacto.builder import build_scene
from drake_tacto.scene import InputProfile
from drake_tacto.simulate import build_driven_diagram
from drake_tacto.systems.controllers import PressureGraspController


@pytest.mark.parametrize("close_time_s", [0.0, 0.2])
def test_pressure_grasp_closes_even_before_the_first_barometer_block(close_time_s):
    scene = build_scene(scenario("gripper_cylinder", noise_free=True))
    builder = DiagramBuilder()
    inner = builder.AddSystem(scene.diagram)
    bank = scene.sensors
    grasp = builder.AddSystem(PressureGraspController(
        baro_layout=bank.baro_layout, fingers=[0, 0, 1, 1],
        update_period_s=bank.update_period_s, close_time_s=close_time_s))
    builder.Connect(inner.GetOutputPort("baro_samples"), grasp.get_input_port())
    builder.Connect(grasp.get_output_port(), inner.GetInputPort("gripper.tension_N"))
    builder.Connect(builder.AddSystem(ConstantVectorSource([0.0])).get_output_port(),
                    inner.GetInputPort("operator.yaw_rad"))
    diagram = builder.Build()
    sim = Simulator(diagram)
    sim.AdvanceTo(0.6)
    tension = grasp.get_output_port().Eval(grasp.GetMyContextFromRoot(sim.get_context()))
    # Both fingers pull: the grasp closed on the cylinder, regardless of the start time.
    assert np.all(tension > 1.0), tension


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
