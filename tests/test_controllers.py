"""Controllers in the real Diagram: the pressure-feedback grasp closes whenever it starts."""

import numpy as np
import pytest
from conftest import scenario
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from drake_tacto.builder import build_scene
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
