"""Simulated yaw dataset: the chapter 2 rig in Drake, logged as the real rig's listener did.

For every object (57, 65, 80 mm cylinders) and run: the underactuated gripper closes on the
cylinder under pressure feedback (:class:`PressureGraspController`) into a stable grasp;
then an "operator" turns the held object clockwise and counter-clockwise with human-like,
inconsistent moves (random amplitudes, durations, pauses and tremor, from the run's seed).
Logged, each on its own clock: every module's barometer (~400 Hz) and MARG (~970 Hz)
sample, and a top-view camera (~30 Hz) whose label is the angle of the line through the two
markers on the object's top, measured clockwise from the camera x axis (90° at rest), with
marker-detection noise.

Why the yaw is observable: the sensors never see the object's pose. Turning the held
cylinder drags the skins through friction (shear and twist of the compliant structures,
which tilt the MARG chips, changing what their accelerometers and magnetometers read),
shifts the object between the fingers (the underactuated phalanges re-settle, changing the
modules' pressures and orientations; the largest share: with the turning axis 1 mm off
the object's instead of 10, a compact GRU's R² fell from 0.78 to 0.45 on a 9-run probe
with the earlier contact model and the regulating grasp loop), and the moves themselves
show as gyroscope and micro-vibration transients. These responses depend on where the
object has been turned to and on how it got there, which is what the windowed models
learn. The mapping is only learnable across runs because the runs share one rig: the same
four modules (baselines, biases, hard iron: ``device_seed``) and an operator with a
consistent grip habit.
"""

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput, TrajectorySource
from pydrake.trajectories import PiecewisePolynomial
from tqdm import tqdm

from drake_tacto import DIAGRAMS_DIR
from drake_tacto.builder import build_scene, package_map
from drake_tacto.io import set_aside
from drake_tacto.learning.pose.dataset import ModuleStreams, RunRecord, rig_settings, write_run
from drake_tacto.scene import OperatorConfig as HandConfig
from drake_tacto.scene import Scenario, load_scenario
from drake_tacto.systems.controllers import (
    PressureGraspController,
    connect_grasp_controller,
    tendon_excursion_matrix,
)
from drake_tacto.systems.logger import SampleLogger

OBJECTS: dict[str, float] = {"cylinder_57": 0.057, "cylinder_65": 0.065, "cylinder_80": 0.080}


@dataclass
class OperatorConfig:
    """The operator's randomised yaw moves about the grasped object's axis."""

    amplitude_rad: float = 0.45
    """Largest turn away from the rest angle [rad]. Chosen so that the labels' standard
    deviation matches the thesis' (about 0.18 rad, from its window-40 MSE and R²); the
    object lags the hand, so 0.35 gave 0.139 rad."""
    move_s: list[float] = field(default_factory=lambda: [0.8, 2.5])
    """Range of one move's duration [s]."""
    pause_s: list[float] = field(default_factory=lambda: [0.1, 1.2])
    """Range of the pauses between moves [s]."""
    tremor_rad: float = 0.01
    """Amplitude of the hand's tremor [rad]."""
    tremor_hz: list[float] = field(default_factory=lambda: [3.0, 7.0])
    """Range of the tremor frequency [Hz]."""
    axis_offset_m: list[float] = field(default_factory=lambda: [0.0095, 0.0105])
    """Range of the distance between the hand's turning axis and the object's axis [m],
    drawn per run: turning about an offset axis shifts the object between the fingers.
    One operator's grip habit is consistent: with 8–12 mm, the first fold's models (three
    runs) met runs whose shift per radian differed by half, and missed them by 0.05–0.07 rad
    on average (9-run probe, session 16, earlier contact model: compact GRU R² 0.75 → 0.78
    with the habit fixed)."""
    axis_direction_rad: list[float] = field(default_factory=lambda: [-0.05, 0.05])
    """Range of the offset's direction in the object frame [rad] (0: toward the fingertips)."""


@dataclass
class CameraConfig:
    """Top-view camera that tracks the two markers."""

    rate_hz: float = 29.95
    """Frame rate [Hz] (the thesis' table)."""
    jitter_s: float = 0.003
    """Uniform half-width of the frame-time jitter [s]."""
    marker_noise_m: float = 0.0004
    """Std of each marker's detected position in the image plane [m]."""


@dataclass
class GraspConfig:
    """Pressure-feedback grasp before the operator starts."""

    close_time_s: float = 0.2
    target_rise_kPa: float = 3.0
    settle_s: float = 1.5
    """Time from the start to the first camera frame [s]: close and settle."""
    palm_gap_m: float = 0.003
    """The operator presents the object this far from the gripper's palm [m], as a person
    offering it for a power grasp does, so that both phalanges of each finger wrap it and
    all four modules carry load (centred between the joints instead, the 57 and 65 mm
    cylinders were pinched by the distal phalanges alone)."""
    hold_after_settle: bool = True
    """Stop the pressure loop when the operator starts (``settle_s``) and hold each tendon
    where the stable grasp left it (see ``tendon_stiffness_N_m``), so that the turns show in
    the pressures instead of in the loop's corrections; ``False``: the loop keeps regulating
    the pressure during the turns, and the pressures then depend on how long the loop has
    been correcting (9-run probe, session 16, earlier contact model: compact GRU R² 0.78 regulated, 0.85
    held; tuned ridge 0.76 and 0.78). The thesis' fuzzy controller reacted to slip
    (micro-vibration), which a stable grasp does not show."""
    tendon_stiffness_N_m: float | None = 50000.0
    """With ``hold_after_settle``: the servo holds its spool where the grasp left it and
    each tendon is a spring of this stiffness [N/m] (a nylon or Dyneema line of ~0.15 m in
    series with the servo's holding stiffness: 4e3–1e5), so that pushing a finger open
    raises its tension and letting it close lowers it. ``None``: the tensions themselves
    are held (a torque-holding actuator), which leaves each finger free to take any shape
    that friction allows at the same joint torques: the 57 mm cylinder's fingers then kept
    whichever wrap its first turn had left, and a model trained on one 57 mm run missed the
    next (gradient boosting on the aligned samples, trained on run 000: R² 0.16 and −0.25
    on runs 003 and 006 held in tension, 0.72 and 0.71 held in length; session 17)."""
    tendon_damping_Ns_m: float = 100.0
    """The held tendon's damping [N·s/m] (the line's and the servo's losses)."""


@dataclass
class GenerateConfig:
    """What ``drake-tacto pose dataset`` simulates."""

    scene: str = "gripper_cylinder.yaml"
    objects: list[str] = field(default_factory=lambda: list(OBJECTS))
    runs_per_object: int = 5
    frames: int = 900
    """Camera frames per run (900 at 30 Hz: 30 s, the thesis' runs)."""
    operator: OperatorConfig = field(default_factory=OperatorConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    grasp: GraspConfig = field(default_factory=GraspConfig)
    device_seed: int | None = None
    """Seed of the four modules' constants (barometer baselines, MARG biases, hard iron),
    shared by every run as the thesis' rig kept its modules; ``None``: the dataset seed."""


PROFILES: dict[str, dict[str, int]] = {
    "quick": {"runs_per_object": 2, "frames": 150},
    "full": {"runs_per_object": 5, "frames": 900},
}


def operator_profile(rng: np.random.Generator, config: OperatorConfig, start_s: float,
                     end_s: float) -> PiecewisePolynomial:
    """Commanded yaw offset [rad] over time: pauses, smooth moves of random size and pace."""
    t_knots, y_knots = [0.0, start_s], [0.0, 0.0]
    t, yaw = start_s, 0.0
    while t < end_s:
        pause = rng.uniform(*config.pause_s)
        t += pause
        t_knots.append(t)
        y_knots.append(yaw)
        duration = rng.uniform(*config.move_s)
        target = rng.uniform(-config.amplitude_rad, config.amplitude_rad)
        # A move with uneven speed: a smoothstep through a randomly placed midpoint.
        mid_frac = rng.uniform(0.3, 0.7)
        for s in np.linspace(0.0, 1.0, 12)[1:]:
            warped = s ** (math.log(0.5) / math.log(mid_frac))
            t_knots.append(t + s * duration)
            y_knots.append(yaw + (target - yaw) * (3 * warped**2 - 2 * warped**3))
        t += duration
        yaw = target
    times = np.asarray(t_knots)
    values = np.asarray(y_knots)
    f = rng.uniform(*config.tremor_hz)
    phase = rng.uniform(0, 2 * math.pi)
    grid = np.arange(0.0, times[-1] + 0.02, 0.02)
    base = np.interp(grid, times, values)
    tremor = config.tremor_rad * np.sin(2 * math.pi * f * grid + phase) * (grid > start_s)
    return PiecewisePolynomial.FirstOrderHold(grid, (base + tremor)[None, :])


def camera_labels(rng: np.random.Generator, config: CameraConfig, t_frames: np.ndarray,
                  log_t: np.ndarray, log_q: np.ndarray, marker_offset_m: float) -> np.ndarray:
    """Top-view angle [rad] of the marker line at each frame time, clockwise from camera x.

    The camera looks down the world z axis with its image x axis along world y, so a body
    x axis along world x reads 90°; turning the object clockwise (seen from above) raises it.
    """
    q = np.stack([np.interp(t_frames, log_t, log_q[i]) for i in range(4)])
    q /= np.linalg.norm(q, axis=0)
    w, x, y, z = q
    # Body x axis in W (first column of R_WB), projected on the image plane (x_W, y_W).
    ex = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z)])
    a = -marker_offset_m * ex + rng.normal(0.0, config.marker_noise_m, (2, len(t_frames)))
    b = marker_offset_m * ex + rng.normal(0.0, config.marker_noise_m, (2, len(t_frames)))
    d = b - a
    return np.arctan2(d[0], d[1])


#: x of the palm face of underactuated_gripper.sdf in its base frame [m] (the proximal joints'
#: line, where the palm's collision box ends).
PALM_X_M = -0.045


def _object_scenario(config: GenerateConfig, object_name: str) -> Scenario:
    """The scene with ``object_name`` held ``palm_gap_m`` in front of the palm."""
    scenario = load_scenario(DIAGRAMS_DIR / config.scene)
    for d in scenario.directives:
        if d.add_model and d.add_model.name == scenario.object_model:
            d.add_model.file = f"package://drake_tacto/sdf/{object_name}.sdf"
            if object_name in OBJECTS:
                pose = d.add_model.default_free_body_pose["body"]
                x_m = PALM_X_M + OBJECTS[object_name] / 2 + config.grasp.palm_gap_m
                pose.translation = [x_m, *list(pose.translation)[1:]]
    return scenario


@dataclass
class Rig:
    """The chapter 2 rig wired for a run: the builder still open for additions."""

    builder: DiagramBuilder
    scene_system: object
    scene: object
    logger: SampleLogger
    pose_log: object
    sensor_seed: int
    duration_s: float

    def object_track(self, root_context: object) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The object's logged pose: times [s], yaw about world z [rad], p_WO (3, N) [m]."""
        log = self.pose_log.FindLog(root_context)
        w, x, y, z = log.data()[:4]
        yaw_rad = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        return log.sample_times(), yaw_rad, log.data()[4:7]


def build_rig(config: GenerateConfig, object_name: str, rng: np.random.Generator,
              *, meshcat: object | None = None, duration_s: float | None = None,
              device_seed: int | None = None, hand: HandConfig | None = None,
              yaw_profile: PiecewisePolynomial | None = None) -> Rig:
    """Scene + operator profile + pressure grasp controller + sample and pose logs.

    ``device_seed`` fixes the modules' constants (see :class:`GenerateConfig`); ``None``
    keeps ``config.device_seed``, or the scene's own setting when that is ``None`` too.
    ``hand`` replaces the scene's operator hand (its grip stiffness and damping);
    ``yaw_profile`` [rad] the operator's random moves (the draws are made all the same).
    """
    scenario = _object_scenario(config, object_name)
    if hand is not None:
        scenario.operator = replace(hand)  # a copy: the run sets its axis offset
    device = config.device_seed if device_seed is None else device_seed
    if device is not None:
        scenario.tactile.device_seed = int(device)
    offset = rng.uniform(*config.operator.axis_offset_m)
    direction = rng.uniform(*config.operator.axis_direction_rad)
    scenario.operator.axis_offset_m = [offset * math.cos(direction), offset * math.sin(direction)]
    duration = duration_s or config.grasp.settle_s + config.frames / config.camera.rate_hz + 0.1
    builder = DiagramBuilder()
    sensor_seed = int(rng.integers(2**31))
    scene = build_scene(scenario, seed=sensor_seed, meshcat=meshcat)
    inner = builder.AddNamedSystem("scene", scene.diagram)
    moves = operator_profile(rng, config.operator, config.grasp.settle_s, duration)
    profile = builder.AddNamedSystem("operator_profile", TrajectorySource(
        moves if yaw_profile is None else yaw_profile))
    builder.Connect(profile.get_output_port(), inner.GetInputPort("operator.yaw_rad"))
    bank = scene.sensors
    fingers = [0 if name.startswith("module_left") else 1 for name in scenario.modules]
    held_tendon = (config.grasp.hold_after_settle
                   and config.grasp.tendon_stiffness_N_m is not None)
    grasp = builder.AddNamedSystem("grasp_controller", PressureGraspController(
        baro_layout=bank.baro_layout, fingers=fingers, update_period_s=bank.update_period_s,
        close_time_s=config.grasp.close_time_s, target_rise_kPa=config.grasp.target_rise_kPa,
        tension_limit_N=scenario.underactuated_gripper.tension_limit_N,
        hold_from_s=config.grasp.settle_s if config.grasp.hold_after_settle else None,
        tendon_stiffness_N_m=config.grasp.tendon_stiffness_N_m if held_tendon else None,
        tendon_damping_Ns_m=config.grasp.tendon_damping_Ns_m,
        excursion_m_per_rad=tendon_excursion_matrix(
            scene.plant, scene.plant.GetModelInstanceByName(scenario.underactuated_gripper.model),
            scenario.underactuated_gripper)))
    connect_grasp_controller(builder, grasp, baro_samples=inner.GetOutputPort("baro_samples"),
                             tension_input=inner.GetInputPort("gripper.tension_N"),
                             gripper_state=inner.GetOutputPort("gripper.state"))
    logger = SampleLogger.AddToBuilder(builder, inner.GetOutputPort("marg_samples"),
                                       inner.GetOutputPort("baro_samples"), sensors=bank)
    pose_log = LogVectorOutput(inner.GetOutputPort("object.state"), builder, 0.002)
    return Rig(builder, inner, scene, logger, pose_log, sensor_seed, duration)


def model_digests(scenario: Scenario) -> dict[str, str]:
    """A short SHA-256 of each model file that the scene's directives add, but the object's,
    by its URL: a changed gripper or module model changes it."""
    packages = package_map()
    return {url: hashlib.sha256(Path(packages.ResolveUrl(url)).read_bytes()).hexdigest()[:16]
            for url in sorted({d.add_model.file for d in scenario.directives
                               if d.add_model and d.add_model.name != scenario.object_model})}


def scene_physics(scenario: Scenario) -> dict[str, Any]:
    """The scene file's physics that a run depends on (which GenerateConfig names but does
    not hold): plant step [s], contact approximation, skin settings, the operator's grip
    (``hand``: its stiffness and damping; the turning axis's offset is drawn per run from
    :class:`OperatorConfig`) and the digests of its model files (:func:`model_digests`)."""
    hand = None
    if scenario.operator is not None:
        hand = {k: v for k, v in asdict(scenario.operator).items() if k != "axis_offset_m"}
    return {"time_step_s": scenario.time_step_s,
            "discrete_contact_approximation": scenario.discrete_contact_approximation,
            "skin": json.loads(json.dumps(asdict(scenario.tactile.skin))),
            "hand": json.loads(json.dumps(hand)),
            "models": model_digests(scenario)}


def current_rig_settings(config: GenerateConfig, scenario: Scenario) -> dict[str, Any]:
    """:func:`rig_settings` of the runs that ``config`` on ``scenario`` makes now."""
    settings = rig_settings({"config": json.loads(json.dumps(asdict(config))),
                             "scene": scene_physics(scenario)})
    assert settings is not None
    return settings


def simulate_run(config: GenerateConfig, object_name: str, run_index: int, seed: int,
                 ) -> RunRecord:
    """One run: grasp, operator moves, logs; deterministic in ``seed``."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, run_index, 0x5EED]))
    device_seed = seed if config.device_seed is None else config.device_seed
    rig = build_rig(config, object_name, rng, device_seed=device_seed)
    scenario, logger, pose_log = rig.scene.scenario, rig.logger, rig.pose_log
    sensor_seed = rig.sensor_seed
    diagram = rig.builder.Build()
    simulator = Simulator(diagram)
    simulator.Initialize()
    simulator.AdvanceTo(rig.duration_s)

    cam = config.camera
    period = 1.0 / cam.rate_hz
    k = np.arange(config.frames)
    t_frames = (config.grasp.settle_s + k * period
                + rng.uniform(-cam.jitter_s, cam.jitter_s, config.frames))
    log = pose_log.FindLog(simulator.get_context())
    marker = 0.6 * OBJECTS.get(object_name, 0.065) / 2
    yaw = camera_labels(rng, cam, t_frames, log.sample_times(), log.data()[:4], marker)

    t0 = config.grasp.settle_s - 0.25  # the listener starts just before the first frame
    modules = []
    for m in range(len(scenario.modules)):
        marg, baro = logger.marg_array(m), logger.baro_array(m)
        marg, baro = marg[marg[:, 0] >= t0], baro[baro[:, 0] >= t0]
        modules.append(ModuleStreams(
            baro_t_s=baro[:, 0], baro_counts=baro[:, 1], marg_t_s=marg[:, 0],
            acc_m_s2=marg[:, 1:4], gyro_rad_s=marg[:, 4:7], mag_gauss=marg[:, 7:10]))
    meta = {
        "n_modules": len(modules), "source": "sim", "seed": int(seed), "run_index": run_index,
        "sensor_seed": sensor_seed, "device_seed": int(device_seed),
        "object": {"name": object_name, "diameter_m": OBJECTS.get(object_name)},
        "modules": list(scenario.modules),
        "config": json.loads(json.dumps(asdict(config))),
        "scene": scene_physics(scenario),
    }
    return RunRecord(camera_t_s=t_frames, camera_yaw_rad=yaw, modules=modules, meta=meta)


def generate_dataset(out_dir: str | Path, *, seed: int = 0, config: GenerateConfig | None = None,
                     progress: bool = True) -> list[Path]:
    """Simulate every object × run and write one run file each into ``out_dir``.

    Run files already in ``out_dir`` (an earlier dataset) are moved to
    ``out_dir/replaced-<k>/`` first, so that the folder holds this dataset alone.
    """
    config = config or GenerateConfig()
    for name in config.objects:
        if name not in OBJECTS:
            raise ValueError(f"unknown object {name!r}; known: {sorted(OBJECTS)}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # Runs of an earlier dataset would join this one (a dataset is every *.npz of its folder).
    earlier = set_aside(out, tuple(sorted(p.name for p in out.glob("*.npz"))))
    if earlier is not None and progress:
        tqdm.write(f"moved the earlier runs in {out} to {earlier}")
    # Recorded in sessions: each session turns every object once, so the time order (and
    # every rolling fold) mixes the objects as a pooled recording does.
    jobs = [(name, r) for r in range(config.runs_per_object) for name in config.objects]
    paths = []
    for i, (name, r) in enumerate(tqdm(jobs, desc="runs", unit="run", disable=not progress)):
        record = simulate_run(config, name, i, seed)
        paths.append(write_run(out / f"{i:03d}_{name}_run{r}.npz", record))
    return paths
