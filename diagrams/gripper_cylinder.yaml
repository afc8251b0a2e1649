# Thesis chapter 2 scene: the underactuated two-finger gripper with a tactile module on
# each phalanx (four modules) holding a cylinder that an operator turns in yaw.
# World frame: x north, y west, z up; the gripper's fingers close in the horizontal plane and
# a top-view camera would look down the z axis.
name: gripper_cylinder
time_step_s: 0.001
contact_model: hydroelastic_with_fallback
directives:
- add_model: {name: gripper, file: package://drake_tacto/sdf/underactuated_gripper.sdf}
- add_weld:
    parent: world
    child: gripper::base
    X_PC: {translation: [0.0, 0.0, 0.30]}
- add_model: {name: module_left_proximal, file: package://drake_tacto/sdf/tactile_module.sdf}
- add_weld: {parent: gripper::left_proximal_pad, child: module_left_proximal::mount}
- add_model: {name: module_left_distal, file: package://drake_tacto/sdf/tactile_module.sdf}
- add_weld: {parent: gripper::left_distal_pad, child: module_left_distal::mount}
- add_model: {name: module_right_proximal, file: package://drake_tacto/sdf/tactile_module.sdf}
- add_weld: {parent: gripper::right_proximal_pad, child: module_right_proximal::mount}
- add_model: {name: module_right_distal, file: package://drake_tacto/sdf/tactile_module.sdf}
- add_weld: {parent: gripper::right_distal_pad, child: module_right_distal::mount}
# The cylinder 3 mm in front of the palm (x = -0.045 in the gripper's base frame): both
# phalanges of each finger wrap it (pose dataset places each cylinder so).
- add_model:
    name: object
    file: package://drake_tacto/sdf/cylinder_65.sdf
    default_free_body_pose: {body: {translation: [-0.0095, 0.0, 0.30]}}
modules: [module_left_proximal, module_left_distal, module_right_proximal, module_right_distal]
object_model: object
underactuated_gripper:
  model: gripper
  tension_limit_N: 40.0
# The operator's hand: a firm grip in yaw, and an arm that holds the object where it is
# (human arm endpoint stiffness is of the order of 10^3 N/m relaxed and several 10^3 N/m
# when a person stiffens the arm to steady what they hold). At 200 N/m the cylinder sank up
# to 3 cm through the grasp as its turns slipped, which a person watching it would not let
# happen, and the fingers' pressures then told its height rather than its yaw. At 1000 N/m
# the wrapped fingers held the 57 mm cylinder back from where the hand took it, by an amount
# that depended on the turns before: a cubic in its true position explained only 70% of its
# yaw's variance (a quadratic in the finger joints 87%); at 3000 N/m, a person steadying
# the object, 85% and 94% (same run, seed 0's run 003).
# The skins' compliance as implicit springs, and a lossy skin contact (Hunt-Crossley 300 s/m
# against the model file's 5): with the explicit bushing and 5 s/m the four-contact wrap of
# the rigid cylinder rocked two skins at 250-430 Hz while held still (accelerometer std up
# to 1.8 m/s^2, against 0.1 now), and every turn rattled them.
tactile:
  skin: {compliance: springs, hunt_crossley_dissipation_s_per_m: 300.0}
operator:
  model: object
  body: body
  torsion_stiffness_Nm_rad: 4.0
  torsion_damping_Nms_rad: 0.005
  force_stiffness_N_m: 3000.0
  force_damping_Ns_m: 10.0
duration_s: 3.0
profiles:
- port: gripper.tension_N
  t_s: [0.0, 0.4, 3.0]
  values: [[0.0, 0.0], [20.0, 20.0], [20.0, 20.0]]
- port: operator.yaw_rad
  t_s: [0.0, 0.8, 1.6, 2.4, 3.0]
  values: [[0.0], [0.0], [0.3], [-0.25], [0.0]]
