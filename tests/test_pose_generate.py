"""The simulated chapter 2 rig: grasp under pressure feedback, operator moves, logged streams."""

from dataclasses import replace

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.trajectories import PiecewisePolynomial

from drake_tacto.learning.pose.align import align_run
from drake_tacto.learning.pose.dataset import read_run, write_run
from drake_tacto.learning.pose.generate import (
    OBJECTS,
    PALM_X_M,
    GenerateConfig,
    build_rig,
    operator_profile,
    simulate_run,
)
from drake_tacto.systems.tactile import TactileConfig, draw_module_params


@pytest.fixture(scope="module")
def record():
    config = GenerateConfig(frames=75)
    return simulate_run(config, "cylinder_57", 0, seed=4)


def test_run_has_the_rigs_streams_and_rates(record, tmp_path):
    assert record.n_modules == 4
    t = record.camera_t_s
    assert len(t) == 75 and 1 / np.diff(t).mean() == pytest.approx(29.95, rel=0.02)
    for m in record.modules:
        span = m.marg_t_s[-1] - m.marg_t_s[0]
        assert len(m.marg_t_s) / span == pytest.approx(970, rel=0.1)
        assert len(m.baro_t_s) / span == pytest.approx(400, rel=0.1)
    # Round trip through the documented file format, with its validation.
    path = write_run(tmp_path / "run.npz", record)
    again = read_run(path)
    np.testing.assert_array_equal(again.camera_yaw_rad, record.camera_yaw_rad)
    assert again.meta["seed"] == 4 and again.meta["object"]["diameter_m"] == 0.057
    # The scene's physics is recorded beside the generator's configuration.
    assert again.meta["scene"]["skin"]["compliance"] == "springs"
    assert again.meta["scene"]["skin"]["hunt_crossley_dissipation_s_per_m"] == 300.0
    report = align_run(again, "run").report
    assert report.mean_label_offset_s < 0.003  # the thesis: within 3 ms


def _held_rises_kPa(record) -> dict[str, float]:
    """Each module's median pressure rise over its baseline once the grasp is held."""
    config = TactileConfig(device_seed=record.meta["device_seed"])
    lo, hi = config.barometer.range_kPa
    kpa_per_count = (hi - lo) / (2**config.barometer.bits - 1)
    baselines = draw_module_params(config, 4, record.meta["sensor_seed"]).baro_baseline
    settle = GenerateConfig().grasp.settle_s
    return {n: float(np.median(lo + m.baro_counts[m.baro_t_s > settle] * kpa_per_count) - b)
            for m, n, b in zip(record.modules, record.meta["modules"], baselines, strict=True)}


@pytest.fixture(scope="module")
def records_per_cylinder(record):
    config = GenerateConfig(frames=45)
    return {"cylinder_57": record, **{name: simulate_run(config, name, 0, seed=4)
                                      for name in ("cylinder_65", "cylinder_80")}}


@pytest.mark.parametrize("name", ["cylinder_57", "cylinder_65", "cylinder_80"])
def test_pressure_feedback_grasp_wraps_every_cylinder_with_both_phalanges(
        records_per_cylinder, name):
    """The fingers conform to the object: all four modules carry load on every cylinder,
    and each finger's mean rise is the controller's target."""
    rises = _held_rises_kPa(records_per_cylinder[name])
    target = GenerateConfig().grasp.target_rise_kPa
    assert min(rises.values()) > 0.5, rises
    for finger in ("left", "right"):
        mine = [r for n, r in rises.items() if n.startswith(f"module_{finger}")]
        assert np.mean(mine) == pytest.approx(target, abs=0.5), (finger, rises)


def test_labels_start_at_rest_and_follow_the_operator(record):
    yaw = record.camera_yaw_rad
    assert abs(np.median(yaw[:5]) - np.pi / 2) < 0.05, "90 degrees at rest"
    smooth = np.convolve(yaw, np.ones(15) / 15, mode="valid")  # marker noise averaged out
    assert np.ptp(smooth) > 0.04, "the operator turned the object"


def test_operator_profile_is_seeded_and_bounded():
    from drake_tacto.learning.pose.generate import OperatorConfig

    cfg = OperatorConfig()
    a = operator_profile(np.random.default_rng(1), cfg, 1.0, 20.0)
    b = operator_profile(np.random.default_rng(1), cfg, 1.0, 20.0)
    c = operator_profile(np.random.default_rng(2), cfg, 1.0, 20.0)
    t = np.linspace(0, 20, 400)
    ya = np.array([a.value(x)[0, 0] for x in t])
    np.testing.assert_array_equal(ya, [b.value(x)[0, 0] for x in t])
    assert not np.allclose(ya, [c.value(x)[0, 0] for x in t])
    assert np.all(ya[t < 1.0] == 0.0)
    assert np.abs(ya).max() <= cfg.amplitude_rad + cfg.tremor_rad + 1e-9


def test_held_object_keeps_its_height_and_shifts_with_the_hand():
    """The operator turns the held cylinder about an offset axis and holds its height."""
    config = GenerateConfig()
    rng = np.random.default_rng(np.random.SeedSequence([0, 1, 0x5EED]))
    rig = build_rig(config, "cylinder_65", rng, device_seed=0, duration_s=6.0)
    simulator = Simulator(rig.builder.Build())
    simulator.AdvanceTo(rig.duration_s)
    t_s, yaw, p_WO = rig.object_track(simulator.get_context())
    held = t_s >= config.grasp.settle_s
    yaw, p_WO = yaw[held], p_WO[:, held]
    assert np.ptp(yaw) > 0.15, "the operator turned the object"
    # A person keeps the object where it was: it does not sink through the grasp as it slips.
    assert np.ptp(p_WO[2]) < 0.002
    # Turning about an axis offset from the object's shifts it across the grasp with the yaw.
    assert abs(np.corrcoef(p_WO[1], yaw)[0, 1]) > 0.8


def _distal_after_a_turn_and_back(tendon_stiffness_N_m):
    """Distal joint angles [rad] (left, right) of the gripper holding the 57 mm cylinder after
    the operator turned it 0.45 rad one way and back to rest, and how far [m] the cylinder
    came into the palm's box at most (negative: it stayed in front of the palm)."""
    config = GenerateConfig()
    config.grasp = replace(config.grasp, tendon_stiffness_N_m=tendon_stiffness_N_m)
    turn = PiecewisePolynomial.FirstOrderHold([0, 1.5, 2.5, 3.5, 4.0], [[0, 0, 0.45, 0, 0]])
    rig = build_rig(config, "cylinder_57", np.random.default_rng(3), device_seed=0,
                    duration_s=4.0, yaw_profile=turn)
    simulator = Simulator(rig.builder.Build())
    simulator.AdvanceTo(4.0)
    plant = rig.scene.plant
    q = plant.GetPositions(plant.GetMyContextFromRoot(simulator.get_context()),
                           plant.GetModelInstanceByName("gripper"))
    _, _, p_WO = rig.object_track(simulator.get_context())
    depth_m = PALM_X_M - (p_WO[0] - OBJECTS["cylinder_57"] / 2)
    return q[1], q[3], float(depth_m.max())


def test_held_tendons_give_the_fingers_one_shape_for_one_object_position():
    # The fingers are mirror images, so the left distal after a turn to one side and back
    # is the right distal after the same turn to the other side: their difference is how
    # much the fingers' shape remembers of the path (the hand is back at rest). Measured with
    # the operator's 3000 N/m grip: 0.0036 rad held in length, 0.074 held in tension (with
    # a 1000 N/m grip, which let the object lag the hand by 1.3 mm, 0.059 and 0.126).
    left, right, depth_m = _distal_after_a_turn_and_back(50000.0)
    assert abs(left - right) < 0.02, (left, right)
    # The wrap pulls the turned cylinder toward the palm (without the palm's collision
    # geometry it went 1.0-1.1 mm into the palm's box); the palm stops it within its
    # compliant contact's penetration.
    assert depth_m < 2e-4, depth_m
    # Held at constant tension the fingers keep whatever wrap the turn left them.
    left, right, _ = _distal_after_a_turn_and_back(None)
    assert abs(left - right) > 0.05, (left, right)


def test_a_new_dataset_sets_the_earlier_runs_aside(tmp_path):
    from drake_tacto.learning.pose.dataset import list_runs
    from drake_tacto.learning.pose.generate import generate_dataset

    (tmp_path / "007_cylinder_80_run4.npz").write_bytes(b"an earlier dataset's run")
    config = GenerateConfig(objects=["cylinder_57"], runs_per_object=1, frames=3)
    paths = generate_dataset(tmp_path, seed=1, config=config, progress=False)
    assert list_runs(tmp_path) == paths == [tmp_path / "000_cylinder_57_run0.npz"]
    assert (tmp_path / "replaced-0" / "007_cylinder_80_run4.npz").read_bytes() == \
        b"an earlier dataset's run"


def test_a_models_provenance_names_the_modules_of_its_runs(record):
    """``pose live`` runs a model on the modules it was trained with (device_seed)."""
    from pathlib import Path

    from drake_tacto.learning.pose.evaluate import _provenance

    aligned = align_run(record, "000_cylinder_57_run0")
    meta = _provenance(Path("d"), [aligned])
    assert meta["device_seeds"] == [4] and record.meta["device_seed"] == 4
    assert meta["run_digests"] == {"000_cylinder_57_run0": aligned.digest()}
    # ... and on the rig that made them (pose live warns on another).
    [rig] = meta["rigs"]
    assert rig["grasp"]["tendon_stiffness_N_m"] == 50000.0
    assert rig["scene"]["skin"]["hunt_crossley_dissipation_s_per_m"] == 300.0
    # The operator's grip is the scene's, not the run's draw of its turning axis.
    assert rig["scene"]["hand"]["force_stiffness_N_m"] == 3000.0
    assert "axis_offset_m" not in rig["scene"]["hand"]
    assert _provenance(Path("d"), [aligned, aligned])["rigs"] == [rig]
    # The gripper and module model files are part of the rig, the object's is not.
    assert sorted(rig["scene"]["models"]) == ["package://drake_tacto/sdf/tactile_module.sdf",
                                              "package://drake_tacto/sdf/underactuated_gripper.sdf"]


def test_a_changed_gripper_model_is_another_rig(tmp_path, monkeypatch):
    import shutil

    from drake_tacto import MODELS_DIR, builder
    from drake_tacto.learning.pose.generate import _object_scenario, scene_physics

    scenario = _object_scenario(GenerateConfig(), "cylinder_65")
    before = scene_physics(scenario)["models"]
    shutil.copytree(MODELS_DIR, tmp_path / "models")
    monkeypatch.setattr(builder, "MODELS_DIR", tmp_path / "models")
    assert scene_physics(scenario)["models"] == before
    gripper = tmp_path / "models" / "sdf" / "underactuated_gripper.sdf"
    gripper.write_text(gripper.read_text().replace("mu_static>0.3<", "mu_static>0.5<"))
    after = scene_physics(scenario)["models"]
    url = "package://drake_tacto/sdf/underactuated_gripper.sdf"
    assert after[url] != before[url]
    assert {k: v for k, v in after.items() if k != url} == {
        k: v for k, v in before.items() if k != url}


def test_a_small_simulated_dataset_trains_and_no_channel_is_the_label(
        records_per_cylinder, tmp_path):
    """Issue 3's tiny end-to-end training, on runs of the simulated rig: the loss falls, and
    no sensor channel reproduces the label (the yaw reaches the model only through the
    modules' physical response)."""
    from drake_tacto.learning.pose.evaluate import load_runs
    from drake_tacto.learning.pose.models import ModelSpec, TrainConfig, fit_model
    from drake_tacto.learning.pose.windows import make_windows

    for i, (name, record) in enumerate(records_per_cylinder.items()):
        write_run(tmp_path / f"{i:03d}_{name}.npz", record)
    windows = make_windows(load_runs(tmp_path), 10)
    x = windows.gather()
    assert x.shape[1:] == (10, 40) and len(windows) > 120
    last = x[:, -1, :]
    corr = [abs(np.corrcoef(last[:, c], windows.y)[0, 1]) for c in range(last.shape[1])
            if np.std(last[:, c]) > 0]
    assert max(corr) < 0.95, max(corr)
    spec = ModelSpec("gru", windows.n_features, 10, (8,), ())
    _, history = fit_model(spec, windows, config=TrainConfig(epochs=5, batch_size=32,
                                                             learning_rate=3e-3),
                           device="cpu", seed=0)
    assert history.train_loss[-1] < 0.7 * history.train_loss[0], history.train_loss


def test_camera_label_is_clockwise_from_the_image_x_axis_and_90_degrees_at_rest():
    """The camera looks down world z with its image x along world y: the object at rest
    (body x along world x) reads 90°; turned clockwise seen from above (negative yaw about
    world z) by 0.2 rad it reads 90° + 0.2 rad; the markers' noise is seeded."""
    from drake_tacto.learning.pose.generate import CameraConfig, camera_labels

    yaw = np.array([0.0, -0.2, 0.3])
    t = np.arange(3.0)
    q = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)])  # w, x, y, z
    exact = camera_labels(np.random.default_rng(0), CameraConfig(marker_noise_m=0.0), t, t, q,
                          0.02)
    np.testing.assert_allclose(exact, np.pi / 2 - yaw, atol=1e-12)
    noisy = [camera_labels(np.random.default_rng(s), CameraConfig(), t, t, q, 0.02)
             for s in (5, 5, 6)]
    np.testing.assert_array_equal(noisy[0], noisy[1])
    assert not np.allclose(noisy[0], noisy[2]) and np.abs(noisy[0] - exact).max() < 0.1

