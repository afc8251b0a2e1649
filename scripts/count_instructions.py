"""Simulate a scene with fixed commands for a given time; run it under valgrind to count
instructions (deterministic, unlike wall time on a shared machine):

    valgrind --tool=callgrind --callgrind-out-file=cg.full.0.45 python scripts/count_instructions.py full 0.45
    callgrind_annotate --inclusive=yes cg.full.0.45 | grep -m1 'Simulator<double>::AdvanceTo'

The per-tick cost is the difference of two durations (0.45 s and 0.05 s) over the ticks
between them (0.4 s / ``time_step_s``: 400 at 1 ms, 160 at 2.5 ms);
``bare`` builds the plant and controllers only, ``full`` adds every sensing system. A scene
without an arm (``gripper_cylinder``) runs its own input profiles instead of fixed commands.
"""

import sys

from pydrake.systems.analysis import Simulator

from drake_tacto import DIAGRAMS_DIR
from drake_tacto.builder import build_scene
from drake_tacto.scene import load_scenario
from drake_tacto.simulate import build_driven_diagram

if __name__ == "__main__":
    variant, duration = sys.argv[1], float(sys.argv[2])
    scene_name = sys.argv[3] if len(sys.argv) > 3 else "arm_cuboid"
    scenario = load_scenario(DIAGRAMS_DIR / f"{scene_name}.yaml")
    if scenario.arm is None:
        diagram, _ = build_driven_diagram(scenario, sensors=variant == "full")
        simulator = Simulator(diagram)
    else:
        scene = build_scene(scenario, sensors=variant == "full")
        simulator = Simulator(scene.diagram)
        context = simulator.get_mutable_context()
        scene.diagram.GetInputPort("arm.q_cmd").FixValue(context, scenario.arm.home_q_rad)
        scene.diagram.GetInputPort("gripper.q_cmd").FixValue(context,
                                                             [scenario.arm.home_gripper_m])
    simulator.Initialize()
    simulator.AdvanceTo(duration)
