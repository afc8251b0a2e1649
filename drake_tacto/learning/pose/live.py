"""``drake-tacto pose live``: a trained yaw model running inside the simulated rig.

The rig of :mod:`.generate` (grasp, operator moves) plus the online estimator
(:func:`~drake_tacto.systems.yaw_estimator.add_online_yaw_estimator`). The replay shows two
needles over the object: green, the camera's angle (truth); red, the estimate, placed in
the recording at the label time it estimates (the estimator runs ``lag_s`` behind). The
plot shows both over time.
"""

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydrake.geometry import Box, Meshcat, Rgba
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Context, LeafSystem

from drake_tacto.io import atomic_write, read_json_mapping, write_atomically
from drake_tacto.learning.pose.generate import (
    OBJECTS,
    GenerateConfig,
    build_rig,
    camera_labels,
    current_rig_settings,
)
from drake_tacto.learning.pose.models import load_model, sidecar_path, stored_alignment
from drake_tacto.simulate import frame_camera
from drake_tacto.systems.yaw_estimator import add_online_yaw_estimator


def _needle_pose(p_WO: np.ndarray, angle_rad: float, dz_m: float) -> RigidTransform:
    """A needle above the object at camera angle θ (clockwise from the camera x = world y):
    needle yaw π/2 − θ."""
    return RigidTransform(RotationMatrix.MakeZRotation(np.pi / 2 - angle_rad),
                          np.asarray(p_WO) + [0.0, 0.0, 0.065 + dz_m])


class _TruthNeedle(LeafSystem):
    """Publishes the object's yaw as the green needle into the Meshcat recording at the
    camera rate (the red estimate needle is set by :func:`run_live` at each label time)."""

    def __init__(self, meshcat: Meshcat, p_WO: np.ndarray, rate_hz: float) -> None:
        super().__init__()
        self._meshcat, self._p = meshcat, np.asarray(p_WO)
        self.DeclareVectorInputPort("object_state", 13)
        for name, color in (("estimate", Rgba(0.9, 0.1, 0.1, 1)), ("truth", Rgba(0.1, 0.8, 0.1, 1))):
            meshcat.SetObject(f"/yaw/{name}", Box(0.09, 0.004, 0.002), color)
        self.DeclarePeriodicPublishEvent(1.0 / rate_hz, 0.0, self._publish)

    def _publish(self, context: Context) -> None:
        q = self.get_input_port(0).Eval(context)[:4]
        w, x, y, z = q / np.linalg.norm(q)
        truth = np.arctan2(1 - 2 * (y * y + z * z), 2 * (x * y + w * z))
        self._meshcat.SetTransform("/yaw/truth", _needle_pose(self._p, truth, 0.0),
                                   context.get_time())


@dataclass
class LiveResult:
    """Estimates [rad] at their label times [s], the object's true camera angle there and
    the angle that the camera reports (with its marker-detection noise, as in the dataset's
    labels, which the offline scores compare against)."""

    t_s: np.ndarray
    estimate_rad: np.ndarray
    truth_rad: np.ndarray
    camera_rad: np.ndarray

    @property
    def mae_rad(self) -> float:
        """Mean absolute error against the true angle [rad]."""
        return float(np.mean(np.abs(self.estimate_rad - self.truth_rad)))

    @property
    def mae_camera_rad(self) -> float:
        """Mean absolute error against the noisy camera labels [rad] (offline scores' kind)."""
        return float(np.mean(np.abs(self.estimate_rad - self.camera_rad)))


class RigMismatchWarning(UserWarning):
    """The rig that ``pose live`` simulates differs from the one the model was trained on."""


def _flat(tree: object, prefix: str = "") -> dict[str, object]:
    if isinstance(tree, dict):
        return {k: v for key, sub in tree.items() for k, v in _flat(sub, f"{prefix}{key}.").items()}
    return {prefix.rstrip("."): tree}


def _check_rig(sidecar: Path, rigs: object, current: dict) -> None:
    """Warn when the model's training runs came from another rig than the current one."""
    if not isinstance(rigs, list) or not rigs:
        warnings.warn(f"{sidecar}: key 'extra.rigs' is missing: the model's training runs do "
                      "not say which rig made them, so the live rig may differ from theirs",
                      RigMismatchWarning, stacklevel=3)
        return
    if current in rigs:
        return
    now, then = _flat(current), _flat(rigs[0])
    changed = sorted(k for k in now.keys() | then.keys() if now.get(k) != then.get(k))
    shown = ", ".join(f"{k}: {then.get(k)!r} -> {now.get(k)!r}" for k in changed[:4])
    more = f" and {len(changed) - 4} more" if len(changed) > 4 else ""
    warnings.warn(f"{sidecar}: the model was trained on another rig than the one simulated "
                  f"now ({shown}{more})", RigMismatchWarning, stacklevel=3)


def run_live(model_path: str | Path, *, object_name: str = "cylinder_65", duration_s: float = 8.0,
             seed: int = 0, device_seed: int | None = None, html: str | Path | None = None,
             plot: str | Path | None = None) -> LiveResult:
    """Simulate the rig with the model estimating the yaw online; optional replay and plot.

    ``device_seed`` picks the modules' constants (baselines, biases, hard iron); None: the
    modules of the model's training runs (its sidecar's ``extra.device_seeds``), the same
    physical modules. ValueError when the sidecar names none or several and none is given.
    A :class:`RigMismatchWarning` when the sidecar's ``extra.rigs`` (the training runs' grasp,
    operator, camera and scene physics) does not hold the rig simulated now.
    """
    model = load_model(model_path)
    sidecar = sidecar_path(model_path)
    extra = read_json_mapping(sidecar).get("extra", {})
    if device_seed is None:
        seeds = extra.get("device_seeds")
        if not isinstance(seeds, list) or len(seeds) != 1:
            raise ValueError(f"{sidecar}: key 'extra.device_seeds' is {seeds!r}, not one seed: "
                             f"give the modules' device_seed (`--device-seed`)")
        device_seed = int(seeds[0])
    config = GenerateConfig()
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x11FE]))
    meshcat = Meshcat() if html is not None else None
    rig = build_rig(config, object_name, rng, meshcat=meshcat, duration_s=duration_s,
                    device_seed=device_seed)
    _check_rig(sidecar, extra.get("rigs"), current_rig_settings(config, rig.scene.scenario))
    features, policy = add_online_yaw_estimator(
        rig.builder, rig.scene_system.GetOutputPort("marg_samples"),
        rig.scene_system.GetOutputPort("baro_samples"), model=model, sensors=rig.scene.sensors,
        label_rate_hz=config.camera.rate_hz,
        reference_module=stored_alignment(model_path).reference_module)
    if meshcat is not None:
        plant = rig.scene.plant
        body = plant.GetBodyByName("body", rig.scene.instances[rig.scene.scenario.object_model])
        p_WO = plant.EvalBodyPoseInWorld(plant.CreateDefaultContext(), body).translation()
        overlay = rig.builder.AddNamedSystem("yaw.overlay",
                                             _TruthNeedle(meshcat, p_WO, config.camera.rate_hz))
        rig.builder.Connect(rig.scene_system.GetOutputPort("object.state"),
                            overlay.get_input_port(0))
    diagram = rig.builder.Build()
    simulator = Simulator(diagram)
    if meshcat is not None:
        frame_camera(meshcat, rig.scene)
        meshcat.StartRecording(frames_per_second=30.0, set_visualizations_while_recording=False)
    simulator.Initialize()
    times, estimates = [], []
    period = 1.0 / config.camera.rate_hz
    k = 1
    while k * period < duration_s:
        simulator.AdvanceTo(k * period + 1e-4)
        ctx = simulator.get_context()
        label = features.GetOutputPort("label_t_s").Eval(features.GetMyContextFromRoot(ctx))[0]
        if label >= config.grasp.settle_s:
            times.append(label)
            estimates.append(policy.GetOutputPort("action").Eval(
                policy.GetMyContextFromRoot(ctx))[0])
            if meshcat is not None:  # the estimate is for its label time, lag_s back
                meshcat.SetTransform("/yaw/estimate",
                                     _needle_pose(p_WO, estimates[-1], 0.004), label)
        k += 1
    log = rig.pose_log.FindLog(simulator.get_context())
    t = np.asarray(times)
    marker = 0.6 * OBJECTS.get(object_name, 0.065) / 2
    truth = camera_labels(np.random.default_rng(0), type(config.camera)(marker_noise_m=0.0),
                          t, log.sample_times(), log.data()[:4], marker)
    camera = camera_labels(np.random.default_rng(np.random.SeedSequence([seed, 0xCA3])),
                           config.camera, t, log.sample_times(), log.data()[:4], marker)
    result = LiveResult(t, np.asarray(estimates), truth, camera)
    if meshcat is not None:
        meshcat.StopRecording()
        meshcat.PublishRecording()
        write_atomically(html, meshcat.StaticHtml())
    if plot is not None:
        _plot(result, Path(plot))
    return result


def _plot(result: LiveResult, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(result.t_s, np.degrees(result.truth_rad), "g-", label="true angle (noise-free camera)")
    ax.plot(result.t_s, np.degrees(result.estimate_rad), "r-", label="online estimate")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("yaw [deg]")
    ax.set_title(f"online yaw estimate, MAE {np.degrees(result.mae_rad):.2f} deg")
    ax.legend()
    fig.tight_layout()
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=120))
    plt.close(fig)
