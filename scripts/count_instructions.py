"""Simulate a scene for a given time; run it under valgrind to count instructions
(deterministic, unlike wall time on a shared machine):

    valgrind --tool=callgrind --callgrind-out-file=cg.full.0.45 \\
        python scripts/count_instructions.py full 0.45
    callgrind_annotate --inclusive=yes cg.full.0.45 | grep -m1 'Simulator<double>::AdvanceTo'

The per-tick cost is the difference of two durations over the ticks between them, e.g.
0.15 s and 0.45 s: 300 ticks at 1 ms, 120 at 2.5 ms. Start the window after the sensors'
first updates (the tactile bank's first 50 ms block, the filters' first samples): those
carry one-time work (numba dispatch, first allocations), about 40 M instructions in the arm
scene, that would otherwise count as per-tick cost. ``bare`` builds the plant and
controllers only, ``full`` adds every sensing system. The arm is held at home with the
jaws open unless ``--profiles`` runs the scene's own input profiles (its default
grasp-and-lift run); a scene without an arm (``gripper_cylinder``) always runs its profiles.
Use a real interpreter path (``$(python -c 'import sys; print(sys.executable)')``): a pyenv
shim confuses callgrind.
"""

import argparse

from pydrake.systems.analysis import Simulator

from drake_tacto import DIAGRAMS_DIR
from drake_tacto.builder import build_scene
from drake_tacto.scene import load_scenario
from drake_tacto.simulate import build_driven_diagram


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("variant", choices=["bare", "full"])
    parser.add_argument("duration_s", type=float)
    parser.add_argument("scene", nargs="?", default="arm_cuboid")
    parser.add_argument("--profiles", action="store_true",
                        help="run the scene's input profiles instead of holding the arm")
    args = parser.parse_args()
    scenario = load_scenario(DIAGRAMS_DIR / f"{args.scene}.yaml")
    sensors = args.variant == "full"
    if scenario.arm is None or args.profiles:
        diagram, _ = build_driven_diagram(scenario, sensors=sensors)
        simulator = Simulator(diagram)
    else:
        scene = build_scene(scenario, sensors=sensors)
        simulator = Simulator(scene.diagram)
        context = simulator.get_mutable_context()
        scene.diagram.GetInputPort("arm.q_cmd").FixValue(context, scenario.arm.home_q_rad)
        scene.diagram.GetInputPort("gripper.q_cmd").FixValue(context,
                                                             [scenario.arm.home_gripper_m])
    simulator.Initialize()
    simulator.AdvanceTo(args.duration_s)


if __name__ == "__main__":
    main()
