"""Scene files → Diagrams: exported ports and clear errors for bad scene files."""

import textwrap

import numpy as np
import pytest
from conftest import scenario
from pydrake.multibody.plant import ContactResults
from pydrake.systems.analysis import Simulator

from drake_tacto.builder import build_scene
from drake_tacto.scene import SceneError, load_scenario
from drake_tacto.simulate import build_driven_diagram

EXPECTED = {
    "arm_cuboid": (
        {"arm.q_cmd": 4, "gripper.q_cmd": 1},
        {"arm.state": 12, "arm.efforts_Nm": 4, "gripper.forces_N": 2, "object.state": 13,
         "q_WC": 8, "delta_q": 8, "module_left.q_WC": 4, "module_right.q_WC": 4,
         "module_left.marg": 10, "module_left.barometer": 3, "module_right.marg": 10,
         "module_right.barometer": 3}),
    "gripper_cylinder": (
        {"gripper.tension_N": 2, "operator.yaw_rad": 1},
        {"gripper.state": 8, "object.state": 13, "q_WC": 16, "delta_q": 16,
         **{f"module_{s}_{p}.{k}": n for s in ("left", "right") for p in ("proximal", "distal")
            for k, n in (("marg", 10), ("barometer", 3), ("q_WC", 4))}}),
    "module_press": (
        {},
        {"object.state": 13, "q_WC": 4, "delta_q": 4, "module.q_WC": 4, "module.marg": 10,
         "module.barometer": 3}),
}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_exported_ports_present_sized_and_connected(name):
    s = scenario(name)
    scene = build_scene(s)
    inputs, outputs = EXPECTED[name]
    d = scene.diagram
    for port, size in inputs.items():
        assert d.GetInputPort(port).size() == size, port
    for port, size in outputs.items():
        assert d.GetOutputPort(port).size() == size, port
    # The full plant state and the contact results (abstract) are exported in every scene.
    plant = scene.plant
    assert d.GetOutputPort("plant.state").size() == plant.num_positions() + plant.num_velocities()
    assert isinstance(d.GetOutputPort("contact_results").Eval(d.CreateDefaultContext()),
                      ContactResults)
    n = len(s.modules)
    for block in ("marg_samples", "baro_samples"):
        layout = getattr(scene.sensors, f"{block[:4]}_layout")
        assert layout.n_modules == n
        assert d.GetOutputPort(block).size() == layout.size
    # Driven by its profiles, every output evaluates: all internal inputs are connected.
    diagram, _ = build_driven_diagram(s)
    sim = Simulator(diagram)
    sim.Initialize()
    sim.AdvanceTo(0.05)
    ctx = sim.get_context()
    for i in range(diagram.num_output_ports()):
        port = diagram.get_output_port(i)
        value = port.Eval(ctx)
        if port.get_name().endswith("q_WC"):
            np.testing.assert_allclose(np.linalg.norm(np.reshape(value, (-1, 4)), axis=1), 1.0,
                                       atol=1e-9)


def _write(tmp_path, text: str):
    path = tmp_path / "scene.yaml"
    path.write_text(textwrap.dedent(text))
    return path


GOOD = """\
name: bench
directives:
- add_model: {name: module, file: package://drake_tacto/sdf/tactile_module.sdf}
- add_weld: {parent: world, child: module::mount}
modules: [module]
"""
GOOD_TABLE = GOOD.replace("modules:", """\
- add_model: {name: table, file: package://drake_tacto/sdf/table.sdf}
- add_weld: {parent: world, child: table::top}
modules:""")


def test_good_minimal_scene_loads(tmp_path):
    s = load_scenario(_write(tmp_path, GOOD))
    scene = build_scene(s, source="scene.yaml")
    assert scene.port_names()[1][:1] == ["plant.state"]
    assert scene.plant.get_discrete_contact_approximation().name == "kLagged"
    assert scene.plant.get_sap_near_rigid_threshold() == 1.0


def test_the_madgwick_gain_reaches_the_filters(tmp_path):
    assert build_scene(load_scenario(_write(tmp_path, GOOD))).filters.gain == 0.1  # ROS default
    s = load_scenario(_write(tmp_path, GOOD + "madgwick: {gain: 0.25}\n"))
    assert build_scene(s).filters.gain == 0.25


def test_exponent_floats_load_as_drake_reads_them(tmp_path):
    s = load_scenario(_write(tmp_path, GOOD + "time_step_s: 1e-3\nduration_s: 2.5E-1\n"))
    assert (s.time_step_s, s.duration_s) == (0.001, 0.25)


def test_scene_sets_the_contact_solver(tmp_path):
    text = GOOD + "discrete_contact_approximation: similar\nsap_near_rigid_threshold: 0.5\n"
    plant = build_scene(load_scenario(_write(tmp_path, text)), source="scene.yaml").plant
    assert plant.get_discrete_contact_approximation().name == "kSimilar"
    assert plant.get_sap_near_rigid_threshold() == 0.5


def test_skin_dissipation_replaces_the_model_files(tmp_path):
    def dissipation(text):
        scene = build_scene(load_scenario(_write(tmp_path, text)), source="scene.yaml")
        inspector = scene.scene_graph.model_inspector()
        skin = scene.plant.GetBodyByName("skin", scene.modules[0].instance)
        (geometry,) = scene.plant.GetCollisionGeometriesForBody(skin)
        props = inspector.GetProximityProperties(geometry)
        return (props.GetProperty("material", "hunt_crossley_dissipation"),
                props.GetProperty("hydroelastic", "hydroelastic_modulus"))
    assert dissipation(GOOD) == (5.0, 1.0e6)  # models/sdf/tactile_module.sdf
    text = GOOD + "tactile: {skin: {hunt_crossley_dissipation_s_per_m: 300.0}}\n"
    assert dissipation(text) == (300.0, 1.0e6)  # the rest of the skin's properties stay
    assert dissipation(GOOD + "tactile: {skin: {hunt_crossley_dissipation_s_per_m: null}}\n") \
        == (5.0, 1.0e6)


@pytest.mark.parametrize("text, words", [
    (GOOD.replace("tactile_module.sdf", "no_such_model.sdf"),
     ["scene.yaml", "directives", "no_such_model.sdf"]),
    (GOOD.replace("name: bench\n", ""), ["scene.yaml", "name"]),
    (GOOD + "time_step_s: fast\n", ["scene.yaml", "time_step_s"]),
    (GOOD + "tactile: {barometer: {rate_hz: [1, 2]}}\n", ["scene.yaml", "rate_hz"]),
    (GOOD + "tactil: {}\n", ["scene.yaml", "tactil"]),
    (GOOD.replace("modules: [module]", "modules: [modul]"), ["scene.yaml", "modules", "modul"]),
    (GOOD + "contact_model: soft\n", ["scene.yaml", "contact_model", "soft"]),
    (GOOD + "discrete_contact_approximation: tamsi\n",
     ["scene.yaml", "discrete_contact_approximation", "tamsi"]),
    (GOOD + "sap_near_rigid_threshold: -1\n", ["scene.yaml", "sap_near_rigid_threshold", "-1"]),
    (GOOD + "profiles: [{port: arm.q_cmd, t_s: [1, 0], values: [[0], [1]]}]\n",
     ["scene.yaml", "profiles", "t_s"]),
    # Optional sections are checked as strictly as the required ones.
    (GOOD + "arm: {model: module, jaw_force_limt_N: 5}\n", ["scene.yaml", "arm.jaw_force_limt_N"]),
    (GOOD + "arm: {model: module, jaw_force_limit_N: strong}\n",
     ["scene.yaml", "arm.jaw_force_limit_N", "number"]),
    (GOOD + "operator: {torsion_dampng: 1}\n", ["scene.yaml", "operator.torsion_dampng"]),
    (GOOD + "tactile: {device_seed: abc}\n", ["scene.yaml", "tactile.device_seed", "integer"]),
    # Values the types cannot express.
    (GOOD + "arm: {model: module, home_q_rad: [0, 0, 0]}\n", ["scene.yaml", "arm.home_q_rad", "4"]),
    (GOOD + "tactile: {barometer: {range_kPa: [50.0]}}\n", ["scene.yaml", "range_kPa"]),
    (GOOD + "tactile: {barometer: {range_kPa: [115, 50]}}\n", ["scene.yaml", "range_kPa"]),
    (GOOD + "tactile: {barometer: {time_constant_s: 0}}\n", ["scene.yaml", "time_constant_s"]),
    (GOOD + "tactile: {marg: {gyro_noise_rad_s: -1}}\n", ["scene.yaml", "gyro_noise_rad_s"]),
    (GOOD + "tactile: {device_seed: -3}\n", ["scene.yaml", "tactile.device_seed"]),
    (GOOD + "madgwick: {gain: -1}\n", ["scene.yaml", "madgwick.gain"]),
    (GOOD + "duration_s: -1\n", ["scene.yaml", "duration_s"]),
    (GOOD + "profiles: [{port: arm.q_cmd, t_s: [0, 1], values: [[0, 1], [1]]}]\n",
     ["scene.yaml", "profiles[0]", "values"]),
    (GOOD + "profiles: [{port: p, t_s: [0], values: [[0]]}, {port: p, t_s: [0], values: [[1]]}]\n",
     ["scene.yaml", "profiles[1]", "'p'"]),
    (GOOD + "duration_s: 1\nduration_s: 2\n", ["scene.yaml", "duration_s", "twice"]),
    (GOOD + "? [a, b]\n: 1\n", ["scene.yaml", "not a plain value", "line 6"]),
    (GOOD + "tactile: {skin: {compliance: rubber}}\n",
     ["scene.yaml", "tactile.skin.compliance", "bushing", "springs"]),
    (GOOD + "tactile: {skin: {force_stiffness_N_per_m: [4000, 0, 4000]}}\n",
     ["scene.yaml", "tactile.skin.force_stiffness_N_per_m", "positive"]),
    (GOOD + "tactile: {skin: {torque_damping_Nms_per_rad: [1.0e-4, 1.0e-4]}}\n",
     ["scene.yaml", "tactile.skin.torque_damping_Nms_per_rad", "3 entries"]),
    (GOOD + "tactile: {skin: {compliance: springs, force_damping_Ns_per_m: [0.0, 3.6, 3.6]}}\n",
     ["scene.yaml", "tactile.skin.force_damping_Ns_per_m", "torsional"]),
    # The explicit bushing diverges at long steps; the implicit springs do not.
    (GOOD + "time_step_s: 0.005\n", ["scene.yaml", "time_step_s", "bushing", "springs"]),
    (GOOD + "time_step_s: 0.0015\ntactile: {update_period_s: 0.048}\n",
     ["scene.yaml", "time_step_s", "bushing", "1.2"]),
    (GOOD + "tactile: {skin: {torque_stiffness_Nm_per_rad: [.inf, 0.1, 0.1]}}\n",
     ["scene.yaml", "tactile.skin.torque_stiffness_Nm_per_rad", "finite"]),
    (GOOD + "tactile: {skin: {hunt_crossley_dissipation_s_per_m: -5}}\n",
     ["scene.yaml", "tactile.skin.hunt_crossley_dissipation_s_per_m", "not negative"]),
    (GOOD + "discrete_contact_approximation: sap\n"
     "tactile: {skin: {hunt_crossley_dissipation_s_per_m: 300}}\n",
     ["scene.yaml", "tactile.skin.hunt_crossley_dissipation_s_per_m", "'sap'"]),
    (GOOD + "time_step_s: .nan\n", ["scene.yaml", "time_step_s", "finite"]),
    (GOOD + "duration_s: .inf\n", ["scene.yaml", "duration_s", "finite"]),
    (GOOD + "tactile: {update_period_s: .inf}\n", ["scene.yaml", "tactile.update_period_s"]),
    # A spread that could draw a negative rate, and a jitter the spread's fastest rate forbids.
    (GOOD + "tactile: {marg: {rate_spread: 0.5}}\n", ["scene.yaml", "tactile.marg.rate_spread",
                                                     "at most 0.2"]),
    (GOOD + "tactile: {marg: {rate_spread: 0.2, jitter_s: 2.0e-4}}\n",
     ["scene.yaml", "tactile.marg.jitter_s", "shortest"]),
    # Parts that are not what their key says.
    (GOOD_TABLE.replace("modules: [module]", "modules: [table]"),
     ["scene.yaml", "modules", "'table'", "not a tactile module"]),
    (GOOD_TABLE + "object_model: table\n", ["scene.yaml", "object_model", "free body"]),
    (GOOD.replace("- add_weld: {parent: world, child: module::mount}\n", ""),
     ["scene.yaml", "modules", "'module'", "mount welded"]),
    (GOOD.replace("child: module::mount", "child: module::skin"),
     ["scene.yaml", "modules", "'module'", "mount welded"]),
    (GOOD.replace("modules: [module]", "modules: [module, module]"),
     ["scene.yaml", "modules", "more than once"]),
    (GOOD_TABLE + "underactuated_gripper: {model: table}\n",
     ["scene.yaml", "underactuated_gripper.model", "left_proximal_joint"]),
    # Values in the wrong place on the plant's clock or outside the sensor's range.
    (GOOD + "tactile: {update_period_s: 0.0505}\n",
     ["scene.yaml", "tactile.update_period_s", "whole number of plant steps"]),
    (GOOD + "tactile: {barometer: {baseline_kPa: 130}}\n",
     ["scene.yaml", "tactile.barometer.baseline_kPa", "range_kPa"]),
    (GOOD + "madgwick: {rest_samples: 0}\n", ["scene.yaml", "madgwick.rest_samples"]),
])
def test_bad_scene_files_name_file_and_key(tmp_path, text, words):
    path = _write(tmp_path, text)
    with pytest.raises(SceneError) as info:
        build_scene(load_scenario(path), source=str(path))
    message = str(info.value)
    for word in words:
        assert word in message, (word, message)


def test_arm_home_outside_the_joint_limits_is_named(diagrams_dir):
    s = load_scenario(diagrams_dir / "arm_cuboid.yaml")
    s.arm.home_q_rad = [0.0, 0.0, 0.0, 3.0]  # joint4 ends at 0.65 pi = 2.042 rad
    with pytest.raises(SceneError, match=r"arm\.yaml: key 'arm\.home_q_rad': joint4 at 3\.0"):
        build_scene(s, source="arm.yaml")


def test_missing_scene_file_is_named(tmp_path):
    with pytest.raises(SceneError, match="nowhere.yaml"):
        load_scenario(tmp_path / "nowhere.yaml")


def test_profile_for_unknown_port_is_named(tmp_path):
    path = _write(tmp_path, GOOD + "profiles: [{port: arm.q_cmd, t_s: [0], values: [[0]]}]\n")
    with pytest.raises(SceneError, match="arm.q_cmd"):
        build_driven_diagram(load_scenario(path), source=str(path))


def test_yaml_merge_keys_still_load(tmp_path):
    # `<<:` is not a duplicated key: the merged keys may be overridden.
    path = _write(tmp_path, GOOD + "madgwick: {<<: {gain: 0.2, start_time_s: 0.5}, start_time_s: 0.3}\n")
    s = load_scenario(path)
    assert (s.madgwick.gain, s.madgwick.start_time_s) == (0.2, 0.3)
