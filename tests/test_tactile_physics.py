"""The tactile modules' signals come from the simulated contact mechanics."""

import numpy as np
import pytest
from conftest import run, scenario, window
from pydrake.common.eigen_geometry import Quaternion
from pydrake.common.schema import Rotation
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.systems.analysis import Simulator

from drake_tacto.builder import build_scene
from drake_tacto.scene import InputProfile
from drake_tacto.simulate import build_driven_diagram
from drake_tacto.systems.tactile import GRAVITY_M_S2, SPRING_LENGTH_M, SkinConfig, skin_springs


def _without_weight(s):
    s.directives = [d for d in s.directives if not (d.add_model and d.add_model.name == "weight")]
    s.object_model = ""
    return s


def test_no_contact_gives_baseline_pressure_within_noise():
    s = _without_weight(scenario("module_press"))
    _, scene, _ = run(s, 0.6, seed=3)
    baro = scene.logger.baro_array(0)
    span = baro[-1, 0] - baro[0, 0]
    assert span > 0.4 and len(baro) / span == pytest.approx(400, rel=0.1)
    p = scene.sensors.module_params(3)
    cfg = s.tactile.barometer
    kPa_per_count = (cfg.range_kPa[1] - cfg.range_kPa[0]) / (2 ** cfg.bits - 1)
    expected = p.baro_baseline[0]
    tolerance = 4 * np.hypot(cfg.noise_kPa, kPa_per_count / np.sqrt(12))
    assert abs(baro[:, 2] - expected).max() < tolerance
    assert abs(baro[:, 2].mean() - expected) < 0.1 * tolerance + kPa_per_count


def test_white_noise_has_its_configured_spread_and_follows_the_seed():
    """At rest without contact every stream is its constant reading plus white noise: the
    spread is the configured one (the barometer's with its quantisation), and two seeds on
    the same modules give uncorrelated noise."""
    residuals = {}
    for seed in (3, 4):
        s = _without_weight(scenario("module_press"))
        s.tactile.device_seed = 11  # the same physical module for both seeds
        _, scene, _ = run(s, 0.6, seed=seed)
        marg, baro = window(scene.logger.marg_array(0), 0.2, 0.6), window(
            scene.logger.baro_array(0), 0.2, 0.6)
        b, m = s.tactile.barometer, s.tactile.marg
        quantum = (b.range_kPa[1] - b.range_kPa[0]) / (2 ** b.bits - 1)
        spreads = {"baro": (baro[:, 2], np.hypot(b.noise_kPa, quantum / np.sqrt(12))),
                   "acc": (marg[:, 1:4], m.acc_noise_m_s2), "gyro": (marg[:, 4:7],
                                                              m.gyro_noise_rad_s),
                   "mag": (marg[:, 7:10], m.mag_noise_gauss)}
        for name, (x, sigma) in spreads.items():
            std = np.std(x, axis=0)
            assert np.all((0.75 * sigma < std) & (std < 1.25 * sigma)), (name, std, sigma)
        residuals[seed] = baro[:, 2] - baro[:, 2].mean(), marg[:, 1] - marg[:, 1].mean()
    for a, b in zip(residuals[3], residuals[4], strict=True):
        n = min(len(a), len(b))
        assert abs(np.corrcoef(a[:n], b[:n])[0, 1]) < 0.3


def test_pressure_increases_with_known_loads():
    masses = [0.05, 0.1, 0.2, 0.4]
    readings = []
    for m in masses:
        s = scenario("module_press", noise_free=True)
        diagram, scene = build_driven_diagram(s, log_samples=True)
        sim = Simulator(diagram)
        plant_context = scene.plant_context(sim.get_mutable_context())
        scene.plant.GetBodyByName("body", scene.instances["weight"]).SetMass(plant_context, m)
        sim.Initialize()
        sim.AdvanceTo(0.8)
        baro = window(scene.logger.baro_array(0), 0.5, 0.75)
        readings.append(baro[:, 2].mean())
    assert np.all(np.diff(readings) > 0), readings
    # The rise is the structure's sensitivity times the weight (quantisation aside).
    cfg = scenario("module_press").tactile.barometer
    rise = np.array(readings) - cfg.baseline_kPa
    np.testing.assert_allclose(rise, cfg.sensitivity_kPa_per_N * GRAVITY_M_S2 * np.array(masses),
                               rtol=0.05, atol=0.07)


def test_accelerometer_reads_gravity_in_chip_frame_at_rest():
    s = _without_weight(scenario("module_press", noise_free=True))
    _, scene, _ = run(s, 0.4)
    marg = window(scene.logger.marg_array(0), 0.1, 0.35)
    assert len(marg) > 200
    # Chip z is the module's outward normal, up here: a resting accelerometer reads +g on z.
    np.testing.assert_allclose(marg[:, 1:4].mean(axis=0), [0, 0, GRAVITY_M_S2], atol=0.02)
    assert marg[:, 1:4].std(axis=0).max() < 1e-3
    # The magnetometer reads Earth's field in the chip frame (aligned with W here).
    np.testing.assert_allclose(marg[:, 7:10].mean(axis=0), s.tactile.marg.earth_field_W_gauss,
                               atol=1e-4)


def test_rotated_chips_read_gravity_and_field_in_their_own_frames():
    # The arm's jaw modules face ±y of the jaws (rotated 90° about x, and the arm's pose):
    # a transposed rotation or a sign error would show here, not on a level chip.
    s = scenario("arm_cuboid", noise_free=True)
    _, scene, sim = run(s, 0.25)
    pc = scene.plant_context(sim.get_mutable_context())
    g_W, B_W = np.array([0.0, 0.0, GRAVITY_M_S2]), np.asarray(s.tactile.marg.earth_field_W_gauss)
    for m, mod in enumerate(scene.modules):
        R_WC = scene.plant.EvalBodyPoseInWorld(
            pc, scene.plant.GetBodyByName("skin", mod.instance)).rotation()
        assert abs(R_WC.col(2)[2]) < 0.5, "the chip is not level"
        marg = window(scene.logger.marg_array(m), 0.15, 0.25)
        np.testing.assert_allclose(marg[:, 1:4].mean(axis=0), R_WC.inverse() @ g_W, atol=0.05)
        np.testing.assert_allclose(marg[:, 7:10].mean(axis=0), R_WC.inverse() @ B_W, atol=2e-3)


def test_gyroscope_reads_a_known_rotation_rate():
    s = scenario("arm_cuboid", noise_free=True)
    home = s.arm.home_q_rad
    rate = 1.0  # rad/s about the base (world z)
    s.profiles = [InputProfile(port="arm.q_cmd", t_s=[0.0, 0.2, 1.2],
                               values=[home, home, [rate * 1.0] + home[1:]])]
    diagram, scene, sim = run(s, 1.0)
    marg = window(scene.logger.marg_array(0), 0.6, 1.0)
    gyro = marg[:, 4:7]
    np.testing.assert_allclose(np.linalg.norm(gyro, axis=1).mean(), rate, rtol=0.03)
    # Direction: world z seen in the chip frame.
    pc = scene.plant_context(sim.get_mutable_context())
    skin = scene.plant.GetBodyByName("skin", scene.modules[0].instance)
    R_WC = scene.plant.EvalBodyPoseInWorld(pc, skin).rotation()
    direction = R_WC.inverse() @ np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(gyro.mean(axis=0) / rate, direction, atol=0.05)


def test_gyroscope_saturates_at_its_range():
    s = scenario("arm_cuboid", noise_free=True)
    s.tactile.marg.gyro_range_dps = 30.0  # 0.52 rad/s, below the 1 rad/s turn
    home = s.arm.home_q_rad
    s.profiles = [InputProfile(port="arm.q_cmd", t_s=[0.0, 0.2, 1.2],
                               values=[home, home, [1.0] + home[1:]])]
    _, scene, _ = run(s, 1.0)
    gyro = window(scene.logger.marg_array(0), 0.6, 1.0)[:, 4:7]
    assert np.abs(gyro).max() == np.radians(30.0)
    assert np.linalg.norm(gyro, axis=1).mean() < 0.9  # the 1 rad/s turn is cut


def test_barometer_and_magnetometer_saturate_at_their_ranges():
    s = scenario("module_press", noise_free=True)
    s.tactile.barometer.range_kPa = [50.0, 101.5]  # the 100 g weight lifts 101.3 to ~102.9
    s.tactile.marg.mag_range_gauss = 0.2  # Earth's field is 0.51 gauss
    _, scene, _ = run(s, 0.6)
    baro = window(scene.logger.baro_array(0), 0.4, 0.6)
    assert np.all(baro[:, 1] == 2 ** s.tactile.barometer.bits - 1)
    assert np.all(baro[:, 2] == 101.5)
    mag = scene.logger.marg_array(0)[:, 7:10]
    assert np.abs(mag).max() == 0.2 and np.any(np.abs(mag) < 0.2)


@pytest.fixture(scope="module")
def held_grasp():
    """The arm scene's default run: descend, close on the cuboid, lift, hold (3 s)."""
    s = scenario("arm_cuboid", noise_free=True)
    s.madgwick.use_magnetometer = True
    diagram, scene, sim = run(s, 3.0)
    return s, diagram, scene, sim


def test_held_grasp_is_stable_without_rattling(held_grasp):
    s, diagram, scene, sim = held_grasp
    ctx = sim.get_context()
    obj = diagram.GetOutputPort("object.state").Eval(ctx)
    assert obj[6] > 0.08, "the cuboid was lifted"
    assert np.linalg.norm(obj[10:13]) < 2e-3 and np.linalg.norm(obj[7:10]) < 0.05
    for m in range(2):
        marg = window(scene.logger.marg_array(m), 2.8, 3.0)
        acc, gyro = marg[:, 1:4], marg[:, 4:7]
        assert np.linalg.norm(acc.mean(axis=0)) == pytest.approx(GRAVITY_M_S2, rel=0.01)
        assert acc.std(axis=0).max() < 0.05, "accelerometer rattles in the held grasp"
        assert np.abs(gyro).max() < 0.01, "gyroscope sees motion in the held grasp"
        baro = window(scene.logger.baro_array(m), 2.8, 3.0)
        assert np.ptp(baro[:, 1]) <= 2, "steady pressure in the held grasp"
        # Both jaws squeeze at the force limit: the pressure rise matches the load.
        rise = baro[:, 2].mean() - s.tactile.barometer.baseline_kPa
        expected = s.tactile.barometer.sensitivity_kPa_per_N * s.arm.jaw_force_limit_N
        assert rise == pytest.approx(expected, rel=0.15)


def test_gripper_holds_the_cylinder_without_rattling():
    """Chapter 2's wrap (four modules on a rigid cylinder, tendon tension constant, the
    operator's hand still) settles. With the explicit bushing and the model file's contact
    dissipation two skins rocked at 250-430 Hz (accelerometer std 1.8 m/s^2, gyroscope up
    to 0.54 rad/s); the scene's implicit springs and lossy skin contact leave a residual
    vibration of about 0.1 m/s^2 near 370 Hz on the right finger, five times the sensor
    noise."""
    s = scenario("gripper_cylinder", noise_free=True)
    s.profiles = [p for p in s.profiles if p.port != "operator.yaw_rad"]
    s.profiles.append(InputProfile(port="operator.yaw_rad", t_s=[0.0, 3.0], values=[[0.0], [0.0]]))
    diagram, scene, sim = run(s, 3.0)
    obj = diagram.GetOutputPort("object.state").Eval(sim.get_context())
    assert np.linalg.norm(obj[7:10]) < 0.01 and np.linalg.norm(obj[10:13]) < 2e-3
    for m in range(4):
        marg = window(scene.logger.marg_array(m), 2.0, 3.0)
        acc, gyro = marg[:, 1:4], marg[:, 4:7]
        assert np.linalg.norm(acc.mean(axis=0)) == pytest.approx(GRAVITY_M_S2, rel=0.01)
        assert acc.std(axis=0).max() < 0.15, f"module {m}'s accelerometer rattles"
        assert np.abs(gyro).max() < 0.1, f"module {m}'s gyroscope sees the skin rock"
        baro = window(scene.logger.baro_array(m), 2.0, 3.0)
        assert np.ptp(baro[:, 1]) <= 2, "steady pressure in the held grasp"
        assert baro[:, 2].mean() - s.tactile.barometer.baseline_kPa > 0.5, "every module loaded"


@pytest.mark.parametrize("phalanx, x_m, back", [
    ("left_proximal", 0.045, 1.0), ("left_distal", 0.040, 1.0),
    ("right_proximal", 0.045, -1.0), ("right_distal", 0.040, -1.0)])
def test_a_phalanx_pushes_back_an_object_that_reaches_it(phalanx, x_m, back):
    """An object that reaches a phalanx where no skin covers it (here 1 mm into its back)
    meets the printed part (a contact pushing it out), not empty space."""
    s = scenario("gripper_cylinder", noise_free=True)
    scene = build_scene(s, seed=0)
    plant = scene.plant
    simulator = Simulator(scene.diagram)
    root = simulator.get_mutable_context()
    scene.diagram.GetInputPort("gripper.tension_N").FixValue(root, np.zeros(2))
    scene.diagram.GetInputPort("operator.yaw_rad").FixValue(root, np.zeros(1))
    context = plant.GetMyMutableContextFromRoot(root)
    body = plant.GetBodyByName(phalanx, plant.GetModelInstanceByName("gripper"))
    X_WP = plant.EvalBodyPoseInWorld(context, body)
    radius_m, half_thickness_m = 0.0325, 0.004
    p_PO = np.array([x_m, back * (half_thickness_m + radius_m - 0.001), 0.0])
    obj = plant.GetBodyByName("body", plant.GetModelInstanceByName(s.object_model))
    plant.SetFreeBodyPose(context, obj, RigidTransform(X_WP @ p_PO))
    phalanx_ids = set(plant.GetCollisionGeometriesForBody(body))
    object_ids = set(plant.GetCollisionGeometriesForBody(obj))
    simulator.AdvanceTo(s.time_step_s)  # the plant's contact results are those of its step
    results = plant.get_contact_results_output_port().Eval(context)
    pushes = []
    for k in range(results.num_hydroelastic_contacts()):
        info = results.hydroelastic_contact_info(k)
        surface = info.contact_surface()
        ids = {surface.id_M(), surface.id_N()}
        assert ids & object_ids and ids & phalanx_ids, "the object touches the phalanx alone"
        f_W = info.F_Ac_W().translational()  # on the body of geometry M
        pushes.append(f_W if surface.id_M() in object_ids else -f_W)
    assert len(pushes) == 1
    outward_W = X_WP.rotation() @ np.array([0.0, back, 0.0])
    assert pushes[0] @ outward_W > 1.0, "the phalanx pushes the object out [N]"


def _angle_deg(R_a: RotationMatrix, R_b: RotationMatrix) -> float:
    return np.degrees(R_a.inverse().multiply(R_b).ToAngleAxis().angle())


def test_filtered_orientation_matches_module_orientation_in_held_grasp(held_grasp):
    s, diagram, scene, sim = held_grasp
    ctx = sim.get_context()
    pc = scene.plant_context(sim.get_mutable_context())
    # Madgwick's Earth frame E: z up, x along the horizontal magnetic field.
    B = np.asarray(s.tactile.marg.earth_field_W_gauss)
    R_WE = RotationMatrix.MakeZRotation(np.arctan2(B[1], B[0]))
    for mod in scene.modules:
        skin = scene.plant.GetBodyByName("skin", mod.instance)
        R_WC = scene.plant.EvalBodyPoseInWorld(pc, skin).rotation()
        q = diagram.GetOutputPort(f"{mod.name}.q_WC").Eval(ctx)
        R_EC = RotationMatrix(Quaternion(q / np.linalg.norm(q)))
        assert _angle_deg(R_WE.inverse() @ R_WC, R_EC) < 2.0


def test_calibrated_marg_filter_matches_the_noisy_module_orientation_in_held_grasp():
    """With every noise, bias and offset on: calibrated (gyro bias and hard iron out), the
    MARG filter tracks the chip within 2°; raw, the hard iron turns its heading away."""
    errors = {}
    for calibrated in (True, False):
        s = scenario("arm_cuboid", noise_free=False)
        s.madgwick.use_magnetometer, s.madgwick.calibrated = True, calibrated
        diagram, scene, sim = run(s, 3.0, log=False)
        ctx, pc = sim.get_context(), scene.plant_context(sim.get_mutable_context())
        B = np.asarray(s.tactile.marg.earth_field_W_gauss)
        R_WE = RotationMatrix.MakeZRotation(np.arctan2(B[1], B[0]))
        errors[calibrated] = []
        for mod in scene.modules:
            R_WC = scene.plant.EvalBodyPoseInWorld(
                pc, scene.plant.GetBodyByName("skin", mod.instance)).rotation()
            q = diagram.GetOutputPort(f"{mod.name}.q_WC").Eval(ctx)
            errors[calibrated].append(
                _angle_deg(R_WE.inverse() @ R_WC, RotationMatrix(Quaternion(q / np.linalg.norm(q)))))
    assert max(errors[True]) < 2.0, errors
    assert max(errors[False]) > 2 * max(errors[True]), errors


@pytest.mark.parametrize("scene_name, duration_s", [("arm_cuboid", 3.0),
                                                     ("gripper_cylinder", 3.0),
                                                     ("module_press", 0.6)])
def test_imu_filter_starts_at_rest_and_tracks_the_tilt(scene_name, duration_s):
    """With every noise, bias and offset of the default sensor model, the IMU filter's tilt
    needs no calibration (the heading would: the hard iron is not calibrated out). Modules
    still moving after the start (fingers closing, a weight bouncing on the skin) must not
    start their filters tilted: every filter tracks its chip within 2° (the arm's in its
    held grasp)."""
    s = scenario(scene_name, noise_free=False)
    diagram, scene, sim = run(s, duration_s, log=False)
    ctx = sim.get_context()
    pc = scene.plant_context(sim.get_mutable_context())
    for mod in scene.modules:
        R_WC = scene.plant.EvalBodyPoseInWorld(
            pc, scene.plant.GetBodyByName("skin", mod.instance)).rotation()
        q = diagram.GetOutputPort(f"{mod.name}.q_WC").Eval(ctx)
        R_EC = RotationMatrix(Quaternion(q / np.linalg.norm(q)))
        up_true = R_WC.inverse() @ np.array([0, 0, 1.0])
        up_est = R_EC.inverse() @ np.array([0, 0, 1.0])
        assert np.degrees(np.arccos(np.clip(up_true @ up_est, -1, 1))) < 2.0, mod.name


def test_orientation_is_as_fresh_as_the_streams_at_a_block_boundary():
    """Read at a multiple of the sensor period (where env steps end), the filter has taken
    in the block the bank published just before, as the sample ports have."""
    s = scenario("arm_cuboid")
    diagram, scene, sim = run(s, 0.5, log=False)
    ctx = sim.get_context()
    filt = scene.diagram.GetSubsystemByName("madgwick")
    t_filtered = filt.GetMyContextFromRoot(ctx).get_discrete_state(2).value()
    for m, mod in enumerate(scene.modules):
        t_marg = diagram.GetOutputPort(f"{mod.name}.marg").Eval(ctx)[0]
        assert t_filtered[m] == t_marg and 0.5 - 0.002 < t_marg <= 0.5


def test_same_seed_same_logs_other_seed_other_noise():
    def logs(seed):
        _, scene, _ = run(scenario("module_press"), 0.3, seed=seed)
        return scene.logger.marg_array(0), scene.logger.baro_array(0)

    a, b, c = logs(7), logs(7), logs(8)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert a[0].shape[0] > 0 and a[1].shape[0] > 0
    n = min(len(a[0]), len(c[0]))
    assert not np.allclose(a[0][:n, 1:], c[0][:n, 1:])
    assert not np.array_equal(a[0][:n, 0], c[0][:n, 0]), "each run has its own sample clock"


def test_streams_have_their_own_rates_and_jitter():
    _, scene, _ = run(scenario("module_press"), 1.0, seed=1)
    marg, baro = scene.logger.marg_array(0), scene.logger.baro_array(0)
    dt_m, dt_b = np.diff(marg[:, 0]), np.diff(baro[:, 0])
    assert np.all(dt_m > 0) and np.all(dt_b > 0)
    assert 1 / dt_m.mean() == pytest.approx(970, rel=0.1)
    assert 1 / dt_b.mean() == pytest.approx(400, rel=0.05)
    assert dt_m.std() > 1e-5 and dt_b.std() > 1e-5, "timestamps jitter"
    # Saturation: counts within the 10-bit range; the accelerometer within ±2 g.
    assert baro[:, 1].min() >= 0 and baro[:, 1].max() <= 1023
    assert np.abs(marg[:, 1:4]).max() <= 2 * GRAVITY_M_S2


def test_device_seed_keeps_the_modules_constants_across_runs():
    from drake_tacto.systems.tactile import TactileConfig, draw_module_params

    rig = TactileConfig(device_seed=5)
    a, b = draw_module_params(rig, 4, seed=1), draw_module_params(rig, 4, seed=2)
    for name in ("baro_baseline", "acc_bias", "gyro_bias", "hard_iron"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert np.abs(getattr(a, name)).max() > 0
    assert not np.array_equal(a.marg_phase, b.marg_phase), "each run has its own clock"
    assert not np.array_equal(a.baro_period, b.baro_period)
    per_run = TactileConfig()
    c, d = draw_module_params(per_run, 4, seed=1), draw_module_params(per_run, 4, seed=2)
    assert not np.array_equal(c.hard_iron, d.hard_iron)
    other_rig = draw_module_params(TactileConfig(device_seed=6), 4, seed=1)
    assert not np.array_equal(a.hard_iron, other_rig.hard_iron)


@pytest.mark.parametrize("seed", [-1, 2**53, 1.5])
def test_seed_out_of_the_exact_range_is_refused(seed):
    # The seed travels as a double: beyond 2**53 two seeds would give the same noise.
    with pytest.raises(ValueError, match="seed"):
        build_scene(scenario("module_press"), seed=seed)


def test_per_seed_constants_cache_stays_small():
    # The envs draw a sensor seed per episode: the bank keeps only a few seeds' constants.
    bank = build_scene(scenario("module_press")).sensors
    for seed in range(50):
        bank._packed_params(seed)
    assert len(bank._params_cache) <= 8
    np.testing.assert_array_equal(bank._packed_params(3)[0], bank._packed_params(3)[0])


def test_skin_springs_have_the_configured_stiffness_and_damping():
    # Small-deflection stiffness of the nine springs about the skin frame's origin:
    # K = Σ k u uᵀ over [u; p × u] (u the spring's axis, p its skin end), and D alike.
    cfg = SkinConfig(force_stiffness_N_per_m=[4000.0, 3000.0, 5000.0],
                     torque_stiffness_Nm_per_rad=[0.1, 0.2, 0.05],
                     force_damping_Ns_per_m=[3.6, 2.0, 4.0],
                     torque_damping_Nms_per_rad=[1.2e-4, 3e-4, 1e-4])
    K, D = np.zeros((6, 6)), np.zeros((6, 6))
    for p_mount, p_skin, stiffness, damping in skin_springs(cfg):
        u = (p_skin - p_mount) / np.linalg.norm(p_skin - p_mount)
        assert np.linalg.norm(p_skin - p_mount) == pytest.approx(SPRING_LENGTH_M)
        assert stiffness >= 0 and damping >= 0
        g = np.concatenate([u, np.cross(p_skin, u)])
        K += stiffness * np.outer(g, g)
        D += damping * np.outer(g, g)
    np.testing.assert_allclose(K, np.diag(cfg.force_stiffness_N_per_m + cfg.torque_stiffness_Nm_per_rad),
                               atol=1e-9)
    np.testing.assert_allclose(D, np.diag(cfg.force_damping_Ns_per_m + cfg.torque_damping_Nms_per_rad),
                               atol=1e-12)


def _skin_deflection(compliance: str, time_step_s: float, *, weight_kg: float | None,
                     sideways: bool = False) -> tuple[np.ndarray, float]:
    """Steady deflection of module_press's skin on its mount (p_RS [m], skin_rest frame R)
    and the barometer's mean reading [kPa], noise-free."""
    s = scenario("module_press", noise_free=True, time_step_s=time_step_s)
    s.tactile.skin.compliance = compliance
    if sideways:  # the module on its side: its own weight shears the skin along its y axis
        s.directives[1].add_weld.X_PC.rotation = Rotation(RotationMatrix.MakeXRotation(np.pi / 2))
    if weight_kg is None:
        s.directives = s.directives[:2]
        s.object_model = ""
    diagram, scene, sim = run(s, 0.1, log=True)
    pc = scene.plant_context(sim.get_mutable_context())
    if weight_kg is not None:
        scene.plant.GetBodyByName("body", scene.instances["weight"]).SetMass(pc, weight_kg)
    sim.AdvanceTo(0.8)
    instance = scene.modules[0].instance
    rest = scene.plant.GetFrameByName("skin_rest", instance)
    p_RS = scene.plant.GetBodyByName("skin", instance).body_frame().CalcPose(pc, rest).translation()
    return p_RS, window(scene.logger.baro_array(0), 0.5, 0.75)[:, 2].mean()


@pytest.mark.parametrize("compliance, time_step_s", [("bushing", 0.001), ("springs", 0.001),
                                                     ("springs", 0.005)])
def test_both_skin_compliances_deflect_by_load_over_stiffness(compliance, time_step_s):
    k = SkinConfig().force_stiffness_N_per_m[0]
    # Normal: a 0.2 kg weight compresses the skin by m g / k and loads the barometer.
    p_RS, baro_kPa = _skin_deflection(compliance, time_step_s, weight_kg=0.2)
    skin_kg = 0.005
    assert -p_RS[2] == pytest.approx((0.2 + skin_kg) * GRAVITY_M_S2 / k, rel=0.02)
    cfg = scenario("module_press").tactile.barometer
    assert baro_kPa - cfg.baseline_kPa == pytest.approx(
        cfg.sensitivity_kPa_per_N * 0.2 * GRAVITY_M_S2, abs=0.07)
    # Shear: on its side, the skin's own weight pulls it along the surface by m g / k.
    p_RS, _ = _skin_deflection(compliance, time_step_s, weight_kg=None, sideways=True)
    assert np.linalg.norm(p_RS) == pytest.approx(skin_kg * GRAVITY_M_S2 / k, rel=0.02)
    assert abs(p_RS[2]) < 1e-3 * np.linalg.norm(p_RS)


def _rocking_cuboid(time_step_s: float, compliance: str) -> tuple[np.ndarray, np.ndarray]:
    """The arm scene's cuboid released 4° tilted on one edge: (tilt [rad], |ω| [rad/s]) every 5 ms."""
    s = scenario("arm_cuboid", time_step_s=time_step_s, profiles=[])
    s.tactile.skin.compliance = compliance
    diagram, scene = build_driven_diagram(s, sensors=False)
    sim = Simulator(diagram)
    plant, cuboid = scene.plant, scene.instances["cuboid"]
    pc = plant.GetMyMutableContextFromRoot(sim.get_mutable_context())
    tilt = np.radians(4.0)
    z = 0.030 * np.cos(tilt) + 0.015 * np.sin(tilt) + 0.0005  # lowest edge 0.5 mm up
    plant.SetFreeBodyPose(pc, plant.GetBodyByName("body", cuboid),
                          RigidTransform(RollPitchYaw(tilt, 0.0, 0.0), [0.16, 0.0, z]))
    sim.Initialize()
    tilts, rates = [], []
    for k in range(1, 81):
        sim.AdvanceTo(0.005 * k)
        q, v = plant.GetPositions(pc, cuboid), plant.GetVelocities(pc, cuboid)
        w, x, y, _ = q[:4] / np.linalg.norm(q[:4])
        tilts.append(np.arccos(np.clip(1.0 - 2.0 * (x * x + y * y), -1.0, 1.0)))
        rates.append(np.linalg.norm(v[:3]))
    return np.array(tilts), np.array(rates)


def test_cuboid_released_tilted_settles_at_the_scene_step_as_at_1ms():
    # Flat-on-flat contact at a step too long for its stiffness wobbles between the edges
    # (Drake's "discrete contact instabilities"; without the cuboid's hydroelastic margin it
    # kept rocking for 0.3-0.6 s at 1 ms and never settled at 2.5 or 4 ms, and the grasp
    # task knocked it over more often: BENCHMARKS.md).
    s = scenario("arm_cuboid")
    for time_step_s, compliance in ((0.001, "bushing"), (s.time_step_s, "springs")):
        tilt, rate = _rocking_cuboid(time_step_s, compliance)
        assert tilt[0] > np.radians(3.0), "released tilted"
        assert tilt[-20:].max() < np.radians(0.05) and rate[-20:].max() < 0.01, (
            f"{time_step_s} s: still moving after 0.3 s (tilt {np.degrees(tilt[-1]):.2f}°, "
            f"|ω| {rate[-1]:.3f} rad/s)")


def test_a_chip_frame_off_the_skin_axes_is_refused():
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
    from pydrake.multibody.tree import FixedOffsetFrame
    from pydrake.systems.framework import DiagramBuilder

    from drake_tacto import MODELS_DIR
    from drake_tacto.systems.tactile import TactileConfig, TactileModuleHandles, add_tactile_sensors

    builder = DiagramBuilder()
    plant, _ = AddMultibodyPlantSceneGraph(builder, time_step=0.001)
    (instance,) = Parser(plant).AddModels(str(MODELS_DIR / "sdf" / "tactile_module.sdf"))
    skin = plant.GetBodyByName("skin", instance)
    plant.AddFrame(FixedOffsetFrame("chip_turned", skin.body_frame(),
                                    RigidTransform(RollPitchYaw(0.0, 0.0, 0.3), [0, 0, 0.003])))
    plant.Finalize()
    handles = TactileModuleHandles("m", instance, chip_frame_name="chip_turned")
    with pytest.raises(ValueError, match=r"module 'm': frame 'chip_turned' must be fixed to body "
                                         r"'skin' without rotation .*rpy \[0\.0, 0\.0, 0\.3\]"):
        add_tactile_sensors(builder, plant, [handles], TactileConfig())


@pytest.mark.parametrize("name, duration_s", [("module_press", 0.5), ("arm_cuboid", 0.4)])
def test_every_buffered_tick_is_the_plant_state_at_its_time(name, duration_s):
    # The bank's update at m·P − h/2 must see, as tick i, the state after the plant step
    # that ends at m·P − (N−1−i)·h: never the state one step earlier, never a stale block.
    diagram, scene = build_driven_diagram(scenario(name, noise_free=True), seed=0)
    sim = Simulator(diagram)
    plant, bank = scene.plant, scene.sensors
    plant_context = plant.GetMyContextFromRoot(sim.get_context())
    bank_context = bank.GetMyContextFromRoot(sim.get_context())
    h, n_ticks = plant.time_step(), bank.ticks_per_update
    instance = scene.modules[0].instance
    sim.Initialize()
    states, checked = {}, 0
    for k in range(round(duration_s / h)):
        sim.AdvanceTo((k + 0.25) * h)  # between the step at k·h and the next
        states[k + 1] = plant.GetPositionsAndVelocities(plant_context, instance).copy()
        if (k + 1) % n_ticks == 0:
            sim.AdvanceTo((k + 0.75) * h)  # just after the bank's update
            ticks = bank.get_input_port(0).Eval(bank_context).reshape(
                n_ticks, len(bank.module_names), -1)
            for i in range(n_ticks):
                np.testing.assert_array_equal(ticks[i, 0, :13], states[k + 1 - (n_ticks - 1 - i)],
                                              err_msg=f"update ending at step {k + 1}, tick {i}")
            checked += 1
    assert checked >= 8 and len(np.unique([s[4:7].round(9).tobytes() for s in states.values()])) > 10


def test_the_sensors_add_no_simulator_stop_per_tick():
    # The tick buffer updates with the plant's steps; only the bank's and the filters'
    # updates (once per block, between steps) may add stops of their own.
    s = scenario("module_press", noise_free=True)
    steps = {}
    for sensors in (False, True):
        diagram, scene = build_driven_diagram(s, seed=0, sensors=sensors)
        sim = Simulator(diagram)
        sim.Initialize()
        sim.AdvanceTo(0.3)
        steps[sensors] = sim.get_num_steps_taken()
    blocks = round(0.3 / s.tactile.update_period_s)
    assert steps[False] == round(0.3 / s.time_step_s)
    assert steps[False] < steps[True] <= steps[False] + 2 * blocks + 1, steps


def test_the_tick_buffer_refuses_a_plant_stepped_by_a_discrete_update():
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
    from pydrake.systems.framework import DiagramBuilder

    from drake_tacto import MODELS_DIR
    from drake_tacto.systems.tactile import TactileConfig, TactileModuleHandles, add_tactile_sensors

    builder = DiagramBuilder()
    plant, _ = AddMultibodyPlant(MultibodyPlantConfig(time_step=0.001,
                                                      use_sampled_output_ports=False), builder)
    (instance,) = Parser(plant).AddModels(str(MODELS_DIR / "sdf" / "tactile_module.sdf"))
    plant.Finalize()
    with pytest.raises(ValueError, match=r"unrestricted update .*use_sampled_output_ports"):
        add_tactile_sensors(builder, plant, [TactileModuleHandles("m", instance)],
                            TactileConfig())


def test_a_run_started_between_sensor_blocks_is_refused_clearly():
    """The tick buffer has recorded nothing before a run's start: started off a
    block boundary, the first block would hold empty ticks; started on one (here the second
    block's start) the run is fine."""
    for start_s, ok in ((0.013, False), (0.05, True)):
        diagram, scene = build_driven_diagram(scenario("module_press", noise_free=True),
                                              log_samples=True)
        sim = Simulator(diagram)
        sim.get_mutable_context().SetTime(start_s)
        sim.Initialize()
        if ok:
            sim.AdvanceTo(0.3)
            baro = scene.logger.baro_array(0)
            assert baro[0, 0] > start_s and np.all(np.isfinite(baro))
        else:
            with pytest.raises(ValueError, match=r"multiple of tactile\.update_period_s"):
                sim.AdvanceTo(0.3)


@pytest.mark.parametrize("name, duration_s", [("arm_cuboid", 1.5), ("gripper_cylinder", 0.3),
                                             ("module_press", 0.3)])
def test_chip_readings_equal_drakes_accelerometer_and_gyroscope(name, duration_s):
    # The bank computes each chip's accelerometer and gyroscope from the buffered skin states;
    # Drake's own systems, fed the plant's ports after the same step, must read the same.
    from pydrake.systems.sensors import Accelerometer, Gyroscope

    from drake_tacto.systems.tactile import _V, _chip_imu

    diagram, scene = build_driven_diagram(scenario(name, noise_free=True), seed=0)
    sim = Simulator(diagram)
    plant, bank = scene.plant, scene.sensors
    plant_context = plant.GetMyContextFromRoot(sim.get_context())
    h = plant.time_step()
    gravity = plant.gravity_field().gravity_vector()
    drake_imus = []
    for i, mod in enumerate(scene.modules):
        skin = plant.GetBodyByName(mod.skin_body_name, mod.instance)
        X_BS = plant.GetFrameByName(mod.chip_frame_name, mod.instance).GetFixedPoseInBodyFrame()
        acc, gyro = Accelerometer(skin, X_BS, gravity), Gyroscope(skin, X_BS)
        drake_imus.append((acc, acc.CreateDefaultContext(), gyro, gyro.CreateDefaultContext()))
        np.testing.assert_array_equal(bank.chip_offsets_m[i], X_BS.translation())
    sim.Initialize()
    prev = [plant.GetPositionsAndVelocities(plant_context, m.instance).copy()
            for m in scene.modules]
    largest_acc, worst = 0.0, 0.0
    for k in range(round(duration_s / h)):
        sim.AdvanceTo((k + 0.25) * h)  # between the step at k·h and the next
        poses = plant.get_body_poses_output_port().Eval(plant_context)
        velocities = plant.get_body_spatial_velocities_output_port().Eval(plant_context)
        accelerations = plant.get_body_spatial_accelerations_output_port().Eval(plant_context)
        for i, mod in enumerate(scene.modules):
            acc, acc_ctx, gyro, gyro_ctx = drake_imus[i]
            for system, ctx in ((acc, acc_ctx), (gyro, gyro_ctx)):
                system.get_body_poses_input_port().FixValue(ctx, poses)
                system.get_body_velocities_input_port().FixValue(ctx, velocities)
            acc.get_body_accelerations_input_port().FixValue(acc_ctx, accelerations)
            tick = np.zeros(19)
            tick[:13] = plant.GetPositionsAndVelocities(plant_context, mod.instance)
            out = np.empty(6)
            _chip_imu(prev[i][_V:_V + 6], tick, h, bank.chip_offsets_m[i],
                      np.asarray(gravity), out)
            expected = np.hstack([acc.get_measurement_output_port().Eval(acc_ctx),
                                  gyro.get_measurement_output_port().Eval(gyro_ctx)])
            worst = max(worst, np.abs(out - expected).max() / (1.0 + np.abs(expected).max()))
            largest_acc = max(largest_acc, np.abs(expected[:3] - [0, 0, GRAVITY_M_S2]).max())
            prev[i] = tick[:13].copy()
    assert worst < 1e-9, worst
    assert largest_acc > 0.5  # the chips moved: more than gravity was checked
