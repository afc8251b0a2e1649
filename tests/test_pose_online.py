"""The online yaw estimator in the Diagram equals the offline model on the same window."""

import json

import numpy as np
import pytest
import torch
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import TrajectorySource

from drake_tacto.builder import build_scene
from drake_tacto.learning.pose.align import align_run
from drake_tacto.learning.pose.dataset import ModuleStreams, RunRecord
from drake_tacto.learning.pose.generate import GenerateConfig, _object_scenario, operator_profile
from drake_tacto.learning.pose.models import ModelSpec, build_model
from drake_tacto.learning.pose.windows import Standardizer, make_windows
from drake_tacto.systems.controllers import PressureGraspController
from drake_tacto.systems.logger import SampleLogger
from drake_tacto.systems.yaw_estimator import add_online_yaw_estimator


def test_online_estimate_equals_offline_prediction():
    torch.manual_seed(0)
    window, n_features = 12, 40
    rng = np.random.default_rng(0)
    counts = np.arange(n_features) % 10 == 0
    standardizer = Standardizer(mean=np.where(counts, 820.0, 0.0),
                                std=np.where(counts, 20.0, 0.3))
    model = build_model(ModelSpec("gru", n_features, window, recurrent=(8,), dense=(4,)),
                        standardizer)

    config = GenerateConfig()
    scenario = _object_scenario(config, "cylinder_65")
    scene = build_scene(scenario, seed=5)
    builder = DiagramBuilder()
    inner = builder.AddNamedSystem("scene", scene.diagram)
    profile = builder.AddSystem(TrajectorySource(
        operator_profile(rng, config.operator, 0.5, 2.0)))
    builder.Connect(profile.get_output_port(), inner.GetInputPort("operator.yaw_rad"))
    bank = scene.sensors
    grasp = builder.AddSystem(PressureGraspController(
        baro_layout=bank.baro_layout, fingers=[0, 0, 1, 1],
        update_period_s=bank.update_period_s))
    builder.Connect(inner.GetOutputPort("baro_samples"), grasp.get_input_port())
    builder.Connect(grasp.get_output_port(), inner.GetInputPort("gripper.tension_N"))
    logger = SampleLogger.AddToBuilder(builder, inner.GetOutputPort("marg_samples"),
                                       inner.GetOutputPort("baro_samples"), sensors=bank)
    features, policy = add_online_yaw_estimator(
        builder, inner.GetOutputPort("marg_samples"), inner.GetOutputPort("baro_samples"),
        model=model, sensors=bank)
    diagram = builder.Build()
    sim = Simulator(diagram)
    sim.Initialize()
    online = {}
    for k in range(30, 45):
        t = k / 29.95
        sim.AdvanceTo(t + 1e-4)
        ctx = sim.get_context()
        label = features.GetOutputPort("label_t_s").Eval(features.GetMyContextFromRoot(ctx))[0]
        online[label] = policy.GetOutputPort("action").Eval(policy.GetMyContextFromRoot(ctx))[0]

    modules = []
    for m in range(4):
        marg, baro = logger.marg_array(m), logger.baro_array(m)
        modules.append(ModuleStreams(baro[:, 0], baro[:, 1], marg[:, 0], marg[:, 1:4],
                                     marg[:, 4:7], marg[:, 7:10]))
    labels = np.array(sorted(online))
    record = RunRecord(labels, np.zeros_like(labels), modules,
                       {"n_modules": 4, "source": "sim"})
    run = align_run(record, "online")
    windows = make_windows([run], window)
    offline = model.predict(windows.gather())
    assert len(offline) >= 12
    by_time = dict(zip(windows.label_t_s, offline, strict=True))
    for t, y in by_time.items():
        np.testing.assert_allclose(online[t], y, atol=1e-5)
    assert np.ptp(list(by_time.values())) > 0, "the estimate follows the changing window"


def test_live_scene_writes_replay_with_estimate_and_plot(tmp_path):
    from test_replay import recorded_animations

    from drake_tacto.learning.pose.live import RigMismatchWarning, run_live
    from drake_tacto.learning.pose.models import save_model

    n_features, window = 40, 8
    model = build_model(ModelSpec("ridge", n_features, window),
                        Standardizer(mean=np.zeros(n_features), std=np.full(n_features, 50.0)))
    model.intercept = np.pi / 2
    path = save_model(tmp_path / "ridge.safetensors", model)
    with pytest.raises(ValueError, match="extra.device_seeds"):  # which modules? unknown
        run_live(path, duration_s=2.2)
    with pytest.warns(RigMismatchWarning, match="extra.rigs"):  # which rig? unknown
        result = run_live(path, duration_s=2.2, device_seed=0, html=tmp_path / "live.html",
                          plot=tmp_path / "live.png")
    assert len(result.t_s) >= 15 and np.all(np.isfinite(result.estimate_rad))
    assert abs(np.median(result.truth_rad) - np.pi / 2) < 0.1
    # The camera's labels carry the dataset's marker noise: two markers 39 mm apart, each
    # 0.4 mm per axis, give about 0.0145 rad of angle noise.
    spread = np.std(result.camera_rad - result.truth_rad)
    assert 0.5 * 0.0145 < spread < 2 * 0.0145
    assert result.mae_camera_rad == pytest.approx(
        np.mean(np.abs(result.estimate_rad - result.camera_rad)))
    [animation] = recorded_animations((tmp_path / "live.html").read_text())
    tracks = {a["path"]: a for a in animation["animations"]}
    assert {"/yaw/estimate", "/yaw/truth"} <= set(tracks)
    # The estimate needle sits at the label times it estimates, not lag_s later.
    clip = tracks["/yaw/estimate"]["clip"]
    frames = [key["time"] for track in clip["tracks"] for key in track["keys"]]
    assert min(frames) / clip["fps"] == pytest.approx(result.t_s[0], abs=1.5 / clip["fps"])
    assert (tmp_path / "live.png").stat().st_size > 10_000


def test_live_warns_when_the_model_was_trained_on_another_rig(tmp_path):
    import warnings

    from drake_tacto.learning.pose.generate import current_rig_settings
    from drake_tacto.learning.pose.live import RigMismatchWarning, run_live
    from drake_tacto.learning.pose.models import save_model

    n_features, window = 40, 8
    model = build_model(ModelSpec("ridge", n_features, window),
                        Standardizer(mean=np.zeros(n_features), std=np.ones(n_features)))
    rig = current_rig_settings(GenerateConfig(), _object_scenario(GenerateConfig(), "cylinder_65"))
    same = save_model(tmp_path / "same.safetensors", model,
                      extra={"device_seeds": [0], "rigs": [rig]})
    with warnings.catch_warnings():
        warnings.simplefilter("error", RigMismatchWarning)
        run_live(same, duration_s=0.1)
    older = json.loads(json.dumps(rig))
    older["grasp"]["tendon_stiffness_N_m"] = None  # trained with the tensions held
    other = save_model(tmp_path / "other.safetensors", model,
                       extra={"device_seeds": [0], "rigs": [older]})
    with pytest.warns(RigMismatchWarning, match=r"grasp.tendon_stiffness_N_m: None -> 50000"):
        run_live(other, duration_s=0.1)
    # The operator's grip is part of the rig (models before session 20 held it at 1000 N/m).
    softer = json.loads(json.dumps(rig))
    softer["scene"]["hand"]["force_stiffness_N_m"] = 1000.0
    softer = save_model(tmp_path / "softer.safetensors", model,
                        extra={"device_seeds": [0], "rigs": [softer]})
    with pytest.warns(RigMismatchWarning, match=r"scene.hand.force_stiffness_N_m: 1000.0 -> 3000"):
        run_live(softer, duration_s=0.1)
