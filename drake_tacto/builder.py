"""The one builder: any scene file → a Drake Diagram with named exported ports.

Exported ports (present when the scene has the part):

=========================  ======  ===============================================
port                       size    meaning
=========================  ======  ===============================================
in  ``arm.q_cmd``          4       commanded arm joint positions [rad]
in  ``gripper.q_cmd``      1       commanded jaw opening [m] (−0.010 … 0.019)
in  ``gripper.tension_N``  2       underactuated gripper tendon tensions [N]
in  ``operator.yaw_rad``   1       operator's commanded object yaw [rad]
out ``arm.state``          12      arm + jaw positions and velocities
out ``arm.efforts_Nm``     4       arm joint efforts [N·m]
out ``gripper.forces_N``   2       jaw actuator forces [N]
out ``gripper.state``      8       underactuated gripper joint state
out ``object.state``       13      object free-body state (quaternion, p_WO, ω, v)
out ``marg_samples``       block   MARG samples of all modules (blocks.py)
out ``baro_samples``       block   barometer samples of all modules
out ``<m>.marg``           10      module m's latest MARG sample
out ``<m>.barometer``      3       module m's latest barometer sample
out ``q_WC``               4·n     Madgwick orientation of every chip (w, x, y, z)
out ``delta_q``            4·n     orientation change over the last filter period
out ``<m>.q_WC``           4       module m's Madgwick orientation
out ``plant.state``        —       full plant state
out ``contact_results``    —       the plant's ContactResults (abstract)
=========================  ======  ===============================================
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from pydrake.geometry import (
    CollisionFilterDeclaration,
    GeometrySet,
    Meshcat,
    MeshcatVisualizer,
    MeshcatVisualizerParams,
    Role,
    SceneGraph,
)
from pydrake.multibody.math import SpatialVelocity
from pydrake.multibody.parsing import ModelDirectives, PackageMap, Parser, ProcessModelDirectives
from pydrake.multibody.plant import (
    AddMultibodyPlant,
    MultibodyPlant,
    MultibodyPlantConfig,
)
from pydrake.multibody.tree import ModelInstanceIndex
from pydrake.systems.framework import Context, Diagram, DiagramBuilder
from pydrake.systems.primitives import Demultiplexer

from drake_tacto import MODELS_DIR
from drake_tacto.scene import Scenario, SceneError
from drake_tacto.systems.controllers import (
    actuated_joint_names,
    add_arm_position_control,
    add_operator_command,
    add_operator_hand,
    add_tendon_drive,
    set_jaw_force_limit,
)
from drake_tacto.systems.madgwick import MadgwickFilter
from drake_tacto.systems.tactile import (
    TactileModuleHandles,
    TactileSensorBank,
    add_skin_compliance,
    add_tactile_sensors,
    max_bushing_step_s,
    set_skin_dissipation,
)


@dataclass
class Scene:
    """A built scene: the Diagram and handles into it."""

    scenario: Scenario
    diagram: Diagram
    plant: MultibodyPlant
    scene_graph: SceneGraph
    modules: list[TactileModuleHandles]
    sensors: TactileSensorBank | None = None
    filters: MadgwickFilter | None = None
    meshcat: Meshcat | None = None
    instances: dict[str, ModelInstanceIndex] = field(default_factory=dict)
    logger: object | None = None
    """A SampleLogger when the driving diagram logs samples (see simulate.build_driven_diagram)."""

    def plant_context(self, root_context: Context) -> Context:
        """The plant's context inside ``root_context``."""
        return self.plant.GetMyMutableContextFromRoot(root_context)

    def set_seed(self, root_context: Context, seed: int) -> None:
        """Seed the sensor noise, clocks and calibration constants."""
        if self.sensors is not None:
            self.sensors.set_seed(self.sensors.GetMyMutableContextFromRoot(root_context), seed)

    def place_skins(self, root_context: Context) -> None:
        """Put every skin at its rest pose on its mount (its compliance undeflected, at rest).

        Call after changing the arm or gripper positions in a context.
        """
        pc = self.plant_context(root_context)
        for mod in self.modules:
            rest = self.plant.GetFrameByName("skin_rest", mod.instance).CalcPoseInWorld(pc)
            skin = self.plant.GetBodyByName(mod.skin_body_name, mod.instance)
            self.plant.SetFreeBodyPose(pc, skin, rest)
            self.plant.SetFreeBodySpatialVelocity(
                context=pc, body=skin, V_JpJc=SpatialVelocity.Zero())

    def port_names(self) -> tuple[list[str], list[str]]:
        """Names of the exported (input, output) ports."""
        d = self.diagram
        return ([d.get_input_port(i).get_name() for i in range(d.num_input_ports())],
                [d.get_output_port(i).get_name() for i in range(d.num_output_ports())])


def package_map() -> PackageMap:
    """Drake's default packages plus ``drake_tacto`` (this repository's models/)."""
    packages = PackageMap()
    packages.Add("drake_tacto", str(MODELS_DIR))
    return packages


def _model_instance(plant: MultibodyPlant, name: str, key: str, source: str) -> ModelInstanceIndex:
    if not plant.HasModelInstanceNamed(name):
        raise SceneError(f"{source}: key '{key}': no model instance named {name!r}")
    return plant.GetModelInstanceByName(name)


def build_scene(scenario: Scenario, *, meshcat: Meshcat | None = None, seed: int = 0,
                sensors: bool = True, source: str = "<scenario>") -> Scene:
    """Build the Diagram of ``scenario``.

    Args:
        scenario: the scene (see :func:`drake_tacto.scene.load_scenario`).
        meshcat: when given, a MeshcatVisualizer draws the scene (and can record it).
        seed: seed of the sensor noise, clocks and calibration constants.
        sensors: False builds the bare plant and controllers (for benchmarks).
        source: the scene file's name, used in error messages.
    """
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(
        time_step=scenario.time_step_s, contact_model=scenario.contact_model,
        discrete_contact_approximation=scenario.discrete_contact_approximation,
        sap_near_rigid_threshold=scenario.sap_near_rigid_threshold), builder)
    parser = Parser(plant)
    parser.package_map().AddMap(package_map())
    try:
        ProcessModelDirectives(ModelDirectives(directives=scenario.directives), plant, parser)
    except Exception as err:  # Drake raises RuntimeError/SystemExit-free errors here
        raise SceneError(f"{source}: key 'directives': {err}") from None
    instances = {plant.GetModelInstanceName(ModelInstanceIndex(i)): ModelInstanceIndex(i)
                 for i in range(plant.num_model_instances())}
    modules = [TactileModuleHandles(name, _model_instance(plant, name, "modules", source))
               for name in scenario.modules]
    _check_modules(plant, modules, source)
    module_instances = [m.instance for m in modules]
    add_skin_compliance(plant, module_instances, scenario.tactile.skin)
    if scenario.tactile.skin.hunt_crossley_dissipation_s_per_m is not None:
        set_skin_dissipation(plant, scene_graph, module_instances,
                             scenario.tactile.skin.hunt_crossley_dissipation_s_per_m)
    arm = under = hand = obj = None
    if scenario.arm:
        arm = _model_instance(plant, scenario.arm.model, "arm.model", source)
        set_jaw_force_limit(plant, arm, scenario.arm.jaw_force_limit_N)
        names = actuated_joint_names(plant, arm)
        if not {"joint1", "joint2", "joint3", "joint4"} <= set(names):
            raise SceneError(f"{source}: key 'arm.model': {scenario.arm.model!r} is not an "
                             f"OpenMANIPULATOR-X (actuated joints {names})")
    if scenario.underactuated_gripper:
        under = _model_instance(plant, scenario.underactuated_gripper.model,
                                "underactuated_gripper.model", source)
    if scenario.object_model:
        obj = _model_instance(plant, scenario.object_model, "object_model", source)
    if scenario.operator:
        target = _model_instance(plant, scenario.operator.model, "operator.model", source)
        if not plant.HasBodyNamed(scenario.operator.body, target):
            raise SceneError(f"{source}: key 'operator.body': no body "
                             f"{scenario.operator.body!r} in {scenario.operator.model!r}")
        hand = add_operator_hand(plant, target, scenario.operator)
    if under is not None:
        _check_underactuated(plant, under, scenario.underactuated_gripper.model, source)
    plant.Finalize()
    _check_module_mounts(plant, modules, source)
    _check_object(plant, obj, scenario.object_model, source)
    if modules and scenario.tactile.skin.compliance == "bushing":
        limit = max_bushing_step_s(plant, module_instances, scenario.tactile.skin)
        if scenario.time_step_s > limit:
            raise SceneError(
                f"{source}: key 'time_step_s': {scenario.time_step_s} s is too long for "
                f"tactile.skin.compliance 'bushing' (an explicit force element, stable up to "
                f"about {limit * 1e3:.2f} ms here); use a shorter step or 'springs'")
    if arm is not None:
        lower, upper = plant.GetPositionLowerLimits(), plant.GetPositionUpperLimits()
        for j, name in enumerate(("joint1", "joint2", "joint3", "joint4")):
            i = plant.GetJointByName(name, arm).position_start()
            if not lower[i] <= scenario.arm.home_q_rad[j] <= upper[i]:
                raise SceneError(
                    f"{source}: key 'arm.home_q_rad': {name} at {scenario.arm.home_q_rad[j]} "
                    f"rad is outside its limits [{lower[i]:.4f}, {upper[i]:.4f}] rad")
        q = plant.GetDefaultPositions(arm)
        q[:4] = scenario.arm.home_q_rad
        q[4:6] = scenario.arm.home_gripper_m
        plant.SetDefaultPositions(arm, q)
    _rest_skins_by_default(plant, modules)
    _filter_skin_mount_collisions(plant, scene_graph, modules)

    export_in, export_out = builder.ExportInput, builder.ExportOutput
    if arm is not None:
        q_cmd, g_cmd, efforts, forces = add_arm_position_control(builder, plant, arm)
        export_in(q_cmd, "arm.q_cmd")
        export_in(g_cmd, "gripper.q_cmd")
        export_out(plant.get_state_output_port(arm), "arm.state")
        export_out(efforts, "arm.efforts_Nm")
        export_out(forces, "gripper.forces_N")
    if under is not None:
        export_in(add_tendon_drive(builder, plant, under, scenario.underactuated_gripper),
                  "gripper.tension_N")
        export_out(plant.get_state_output_port(under), "gripper.state")
    if hand is not None:
        export_in(add_operator_command(builder, plant, hand), "operator.yaw_rad")
    if obj is not None:
        export_out(plant.get_state_output_port(obj), "object.state")
    export_out(plant.get_state_output_port(), "plant.state")
    export_out(plant.get_contact_results_output_port(), "contact_results")

    bank = filters = None
    if sensors and modules:
        bank = add_tactile_sensors(builder, plant, modules, scenario.tactile, seed=seed)
        export_out(bank.GetOutputPort("marg_samples"), "marg_samples")
        export_out(bank.GetOutputPort("baro_samples"), "baro_samples")
        for mod in modules:
            export_out(bank.GetOutputPort(f"{mod.name}.marg"), f"{mod.name}.marg")
            export_out(bank.GetOutputPort(f"{mod.name}.barometer"), f"{mod.name}.barometer")
        filters = _add_filters(builder, scenario, bank, modules, export_out)
    if meshcat is not None:
        MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat,
                                       MeshcatVisualizerParams(role=Role.kIllustration))
    diagram = builder.Build()
    diagram.set_name(scenario.name)
    return Scene(scenario, diagram, plant, scene_graph, modules, bank, filters, meshcat,
                 instances)


def _check_modules(plant: MultibodyPlant, modules: list[TactileModuleHandles],
                   source: str) -> None:
    """Modules must be tactile modules."""
    for mod in modules:
        if not (plant.HasBodyNamed(mod.skin_body_name, mod.instance)
                and plant.HasBodyNamed("mount", mod.instance)
                and plant.HasFrameNamed("skin_rest", mod.instance)
                and plant.HasFrameNamed(mod.chip_frame_name, mod.instance)):
            raise SceneError(f"{source}: key 'modules': {mod.name!r} is not a tactile module "
                             f"(models/sdf/tactile_module.sdf: bodies mount and "
                             f"{mod.skin_body_name}, frames skin_rest and "
                             f"{mod.chip_frame_name})")


def _check_module_mounts(plant: MultibodyPlant, modules: list[TactileModuleHandles],
                         source: str) -> None:
    """After Finalize(): each module's skin is its one free body (the mount is welded)."""
    for mod in modules:
        mount = plant.GetBodyByName("mount", mod.instance)
        skin = plant.GetBodyByName(mod.skin_body_name, mod.instance)
        if (plant.num_positions(mod.instance) != 7 or mount.is_floating_base_body()
                or not skin.is_floating_base_body()):
            raise SceneError(f"{source}: key 'modules': module {mod.name!r} must have its "
                             f"mount welded (an add_weld with child {mod.name}::mount), its "
                             f"skin being its only free body ({plant.num_positions(mod.instance)} "
                             f"positions, expected 7)")


#: The actuated joints of an underactuated gripper model (underactuated_gripper.sdf).
TENDON_JOINTS = ("left_proximal_joint", "left_distal_joint", "right_proximal_joint",
                 "right_distal_joint")


def _check_underactuated(plant: MultibodyPlant, instance: ModelInstanceIndex, name: str,
                         source: str) -> None:
    actuated = sorted(actuated_joint_names(plant, instance))
    if actuated != sorted(TENDON_JOINTS):
        raise SceneError(f"{source}: key 'underactuated_gripper.model': {name!r} must have "
                         f"actuators on exactly {', '.join(TENDON_JOINTS)} (it has "
                         f"{actuated or 'none'})")


def _check_object(plant: MultibodyPlant, obj: ModelInstanceIndex | None, obj_name: str,
                  source: str) -> None:
    """The object must be one free body."""
    if obj is not None:
        free = [b for b in plant.GetFloatingBaseBodies()
                if plant.get_body(b).model_instance() == obj]
        if len(free) != 1 or plant.num_positions(obj) != 7:
            raise SceneError(f"{source}: key 'object_model': {obj_name!r} must be a single "
                             f"free body (it has {len(free)} free bodies and "
                             f"{plant.num_positions(obj)} positions)")


def _add_filters(builder: DiagramBuilder, scenario: Scenario, bank: TactileSensorBank,
                 modules: list[TactileModuleHandles], export_out: Callable) -> MadgwickFilter:
    n = len(modules)
    filters = builder.AddNamedSystem("madgwick", MadgwickFilter(
        n_modules=n, max_samples=bank.marg_layout.max_samples,
        gain=scenario.madgwick.gain, use_magnetometer=scenario.madgwick.use_magnetometer,
        update_period_s=bank.update_period_s, start_time_s=scenario.madgwick.start_time_s,
        calibration_input=scenario.madgwick.calibrated,
        rest_samples=scenario.madgwick.rest_samples,
        rest_acc_tol_m_s2=scenario.madgwick.rest_acc_tol_m_s2,
        rest_gyro_tol_rad_s=scenario.madgwick.rest_gyro_tol_rad_s,
        # After the bank's update at P − h/2: each block filtered before the multiple of P.
        update_offset_s=bank.update_period_s - 0.25 * bank.tick_s))
    builder.Connect(bank.GetOutputPort("marg_samples"), filters.GetInputPort("marg_samples"))
    if scenario.madgwick.calibrated:
        builder.Connect(bank.GetOutputPort("calibration"), filters.GetInputPort("calibration"))
    export_out(filters.GetOutputPort("q_WC"), "q_WC")
    export_out(filters.GetOutputPort("delta_q"), "delta_q")
    demux = builder.AddNamedSystem("madgwick.per_module", Demultiplexer(4 * n, 4))
    builder.Connect(filters.GetOutputPort("q_WC"), demux.get_input_port())
    for i, mod in enumerate(modules):
        export_out(demux.get_output_port(i), f"{mod.name}.q_WC")
    return filters


def _rest_skins_by_default(plant: MultibodyPlant, modules: list[TactileModuleHandles]) -> None:
    """Default skin poses at their mounts' rest frames for the default arm configuration."""
    context = plant.CreateDefaultContext()
    for mod in modules:
        rest = plant.GetFrameByName("skin_rest", mod.instance).CalcPoseInWorld(context)
        plant.SetDefaultFloatingBaseBodyPose(plant.GetBodyByName(mod.skin_body_name, mod.instance), rest)


def _filter_skin_mount_collisions(plant: MultibodyPlant, scene_graph: SceneGraph,
                                  modules: list[TactileModuleHandles]) -> None:
    """A skin does not collide with the body that carries its module (its compliance holds it)."""
    manager = scene_graph.collision_filter_manager()
    for mod in modules:
        mount = plant.GetBodyByName("mount", mod.instance)
        carrier = _welded_parent(plant, mount)
        bodies = [mount] + ([carrier] if carrier is not None else [])
        skin = plant.GetBodyByName(mod.skin_body_name, mod.instance)
        carriers = GeometrySet([g for b in bodies for g in plant.GetCollisionGeometriesForBody(b)])
        manager.Apply(CollisionFilterDeclaration().ExcludeBetween(
            GeometrySet(plant.GetCollisionGeometriesForBody(skin)), carriers))


def _welded_parent(plant: MultibodyPlant, body):  # noqa: ANN001, ANN202
    for j in plant.GetJointIndices():
        joint = plant.get_joint(j)
        if joint.child_body().index() == body.index():
            return joint.parent_body()
    return None
