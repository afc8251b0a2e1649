# Test bench: one tactile module welded face-up (z up) 0.1 m above the world origin, with a
# calibration weight resting on its skin. Known loads come from the weight's mass (m·g);
# for a module with nothing on it, remove the weight's directive.
name: module_press
time_step_s: 0.001
contact_model: hydroelastic_with_fallback
directives:
- add_model: {name: module, file: package://drake_tacto/sdf/tactile_module.sdf}
- add_weld:
    parent: world
    child: module::mount
    X_PC: {translation: [0.0, 0.0, 0.1]}
- add_model:
    name: weight
    file: package://drake_tacto/sdf/weight.sdf
    default_free_body_pose: {body: {translation: [0.0, 0.0, 0.1205]}}
modules: [module]
object_model: weight
duration_s: 1.0
