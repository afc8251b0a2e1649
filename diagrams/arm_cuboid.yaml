# Thesis chapter 3 scene: OpenMANIPULATOR-X on a table with a tactile module on each jaw,
# hovering above the 3D-printed cuboid. World frame: x north, y west, z up (table top z = 0).
name: arm_cuboid
# 2.5 ms plant steps with the skins' compliance as implicit springs (the explicit bushing
# needs about 1 ms): grasp outcomes agree with 1 ms steps, at twice the speed (at 4 and 5 ms
# the grasp differs: BENCHMARKS.md). The sensors still sample at their own rates,
# interpolating the physics between steps.
time_step_s: 0.0025
contact_model: hydroelastic_with_fallback
directives:
- add_model: {name: table, file: package://drake_tacto/sdf/table.sdf}
- add_weld: {parent: world, child: table::top}
- add_model: {name: arm, file: package://drake_tacto/sdf/open_manipulator_x.sdf}
- add_weld: {parent: table::top, child: arm::link1}
- add_model: {name: module_left, file: package://drake_tacto/sdf/tactile_module.sdf}
- add_weld:
    parent: arm::gripper_left
    child: module_left::mount
    X_PC: {translation: [0.030, 0.0, 0.0], rotation: !Rpy {deg: [90.0, 0.0, 0.0]}}
- add_model: {name: module_right, file: package://drake_tacto/sdf/tactile_module.sdf}
- add_weld:
    parent: arm::gripper_right
    child: module_right::mount
    X_PC: {translation: [0.030, 0.0, 0.0], rotation: !Rpy {deg: [-90.0, 0.0, 0.0]}}
- add_model:
    name: cuboid
    file: package://drake_tacto/sdf/cuboid.sdf
    default_free_body_pose: {body: {translation: [0.16, 0.0, 0.030]}}
modules: [module_left, module_right]
tactile:
  skin: {compliance: springs}
object_model: cuboid
arm:
  model: arm
  home_q_rad: [0.0, 0.0135, -0.1913, 1.7476]   # end effector 0.10 m above the table, jaws down
  jaw_force_limit_N: 5.0
duration_s: 3.0
# Default run of `drake-tacto simulate`: descend over the cuboid, close, lift, hold.
profiles:
- port: arm.q_cmd
  t_s: [0.0, 0.3, 1.0, 1.6, 2.3, 3.0]
  values:
  - [0.0, 0.0135, -0.1913, 1.7476]
  - [0.0, 0.0135, -0.1913, 1.7476]
  - [0.0, 0.0559, 0.2901, 1.2237]
  - [0.0, 0.0559, 0.2901, 1.2237]
  - [0.0, 0.0135, -0.1913, 1.7476]
  - [0.0, 0.0135, -0.1913, 1.7476]
- port: gripper.q_cmd
  t_s: [0.0, 1.0, 1.4, 3.0]
  values: [[0.019], [0.019], [-0.010], [-0.010]]
