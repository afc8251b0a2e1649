"""``drake-tacto pose``: dataset generation, training, evaluation, the model live in the rig,
import of real recordings."""

import argparse
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from drake_tacto.learning.pose.evaluate import EvalConfig


def _dataset(args: argparse.Namespace) -> int:
    from drake_tacto.learning.pose.generate import PROFILES, GenerateConfig, generate_dataset

    config = GenerateConfig(**PROFILES[args.profile])
    if args.runs is not None:
        config.runs_per_object = args.runs
    if args.frames is not None:
        config.frames = args.frames
    if args.objects:
        config.objects = args.objects
    config.grasp.hold_after_settle = args.hold_grasp
    if args.tendon_stiffness is not None:
        if not (args.tendon_stiffness >= 0 and math.isfinite(args.tendon_stiffness)):
            raise SystemExit(f"--tendon-stiffness {args.tendon_stiffness}: must be >= 0 [N/m]")
        config.grasp.tendon_stiffness_N_m = args.tendon_stiffness or None
    paths = generate_dataset(args.out, seed=args.seed, config=config)
    print(f"wrote {len(paths)} runs to {args.out}")
    return 0


def _config(args: argparse.Namespace) -> "EvalConfig | None":
    """The profile's configuration with ``--epoch-selection``, or None for the profile."""
    if args.epoch_selection is None:
        return None
    from dataclasses import replace

    from drake_tacto.learning.pose.evaluate import EvalConfig

    return replace(EvalConfig.profile(args.profile), epoch_selection=args.epoch_selection)


def _train(args: argparse.Namespace) -> int:
    from drake_tacto.learning.pose.evaluate import train_model

    report = train_model(args.dataset, args.out, kind=args.model, window=args.window,
                         profile=args.profile, device=args.device, seed=args.seed,
                         teacher_path=args.teacher, config=_config(args))
    m = report.metrics
    print(f"wrote {report.model_path}: validation MAE {m['mae']:.4f} rad, "
          f"R² {m['r2']:.3f} ({report.n_train} training, {report.n_val} validation windows)")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from drake_tacto.learning.pose.evaluate import evaluate_model, run_window_sweep

    if args.model is not None:
        result = evaluate_model(args.model, args.dataset, args.out)
        print(json.dumps({"all labels (training runs included)": result.metrics,
                          "labels outside the training spans (for a `pose train` model on "
                          "its dataset: the validation block that chose its epoch)":
                              result.metrics_unseen},
                         indent=2))
        if result.trained_on is None:
            print("(the model's sidecar does not list its training labels)")
        return 0
    result = run_window_sweep(args.dataset, args.out, profile=args.profile, device=args.device,
                              seed=args.seed, workers=args.workers, config=_config(args))
    for path in getattr(result, "files", []):
        print(f"wrote {path}")
    return 0


def _live(args: argparse.Namespace) -> int:
    from drake_tacto.learning.pose.live import run_live

    result = run_live(args.model, object_name=args.object, duration_s=args.duration,
                      seed=args.seed, device_seed=args.device_seed, html=args.html,
                      plot=args.plot)
    for path in (args.html, args.plot):
        if path is not None:
            print(f"wrote {path}")
    if len(result.t_s) == 0:
        print(f"no estimate: --duration {args.duration} s ends before the first camera frame "
              f"of the held grasp; use a longer one")
        return 2
    print(f"online estimate over {len(result.t_s)} frames: MAE {result.mae_rad:.4f} rad "
          f"against the true angle, {result.mae_camera_rad:.4f} rad against the camera's "
          f"noisy labels (as offline scores)")
    return 0


def _import(args: argparse.Namespace) -> int:
    from drake_tacto.learning.pose.dataset import write_run
    from drake_tacto.learning.pose.importer import BagTopics, import_bag_run, import_csv_run

    meta = {"object": {"name": args.object, "diameter_m": args.diameter_m},
            "run_index": args.run_index}
    if args.source.is_dir() and not (args.source / "metadata.yaml").exists() \
            and not list(args.source.glob("*.db3")) and not list(args.source.glob("*.mcap")):
        record = import_csv_run(args.source, meta=meta, reorder=args.reorder)
    else:
        topics = BagTopics(pressure=tuple(args.pressure), imu=tuple(args.imu),
                           mag=tuple(args.mag), angle=args.angle,
                           angle_in_degrees=args.angle_in_degrees)
        record = import_bag_run(args.source, topics, meta=meta, reorder=args.reorder)
    print(f"wrote {write_run(args.out, record)}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``pose`` command and its subcommands to the ``drake-tacto`` parser."""
    pose = sub.add_parser("pose", help="in-hand yaw estimation (thesis chapter 2)")
    cmds = pose.add_subparsers(dest="pose_command", required=True)

    p = cmds.add_parser("dataset", help="simulate the chapter 2 rig and log runs")
    p.add_argument("--out", type=Path, default=Path("runs/pose/dataset"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--profile", choices=["quick", "full"], default="quick",
                   help="quick: 2 runs x 150 frames per object; full: the thesis' 5 x 900")
    p.add_argument("--runs", type=int, default=None, help="runs per object")
    p.add_argument("--frames", type=int, default=None, help="camera frames per run")
    p.add_argument("--objects", nargs="*", default=None,
                   help="cylinder_57 cylinder_65 cylinder_80 (default: all)")
    p.add_argument("--hold-grasp", action=argparse.BooleanOptionalAction, default=True,
                   help="hold the tendons once the grasp is stable (default); "
                        "--no-hold-grasp keeps regulating the pressure during the turns")
    p.add_argument("--tendon-stiffness", type=float, default=None, metavar="N_PER_M",
                   help="the held tendons' stiffness [N/m] (the servo holds its spool; "
                        "default 50000); 0: hold the tensions themselves")
    p.set_defaults(func=_dataset)

    for name, func, text in (("train", _train, "train one model and save it (safetensors)"),
                             ("evaluate", _evaluate, "cross-validated window sweep, tables, "
                              "plots; or score a saved --model")):
        p = cmds.add_parser(name, help=text)
        p.add_argument("dataset", type=Path, help="directory of run files (.npz)")
        p.add_argument("--profile", choices=["quick", "cpu", "full"], default="quick")
        p.add_argument("--device", default="auto", help="cpu, cuda or auto")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--epoch-selection", dest="epoch_selection", default=None,
                       choices=["validation", "inner"],
                       help="which block picks each network's epoch and ridge's penalty: "
                            "the validation block (the thesis; the default) or the last fifth "
                            "of the training windows (scores never seen before)")
        if name == "train":
            p.add_argument("--model", default="lstm",
                           choices=["lstm", "gru", "ridge", "linear", "lstm_distilled"],
                           help="lstm_distilled: the profile's compact LSTM (cpu, full), "
                                "trained on the labels of --teacher")
            p.add_argument("--teacher", type=Path, default=None,
                           help="a saved model (same dataset and window) that labels the "
                                "distilled model's windows")
            p.add_argument("--window", type=int, default=40)
            p.add_argument("--out", type=Path, default=Path("runs/pose/model.safetensors"))
        else:
            p.add_argument("--model", type=Path, default=None, help="a saved model to score")
            p.add_argument("--out", type=Path, default=Path("runs/pose/results"))
            p.add_argument("--workers", type=int, default=1,
                           help="processes that share the iterations (e.g. 2 on 2 cores)")
        p.set_defaults(func=func)

    p = cmds.add_parser("live", help="run a trained model online in the simulated rig")
    p.add_argument("model", type=Path, help="a model saved by `pose train` (.safetensors)")
    p.add_argument("--object", default="cylinder_65",
                   choices=["cylinder_57", "cylinder_65", "cylinder_80"])
    p.add_argument("--duration", type=float, default=8.0, help="simulated time [s]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device-seed", dest="device_seed", type=int, default=None,
                   help="the modules' constants (default: those of the model's training "
                        "runs, from its sidecar)")
    p.add_argument("--html", type=Path, default=None, help="replay with estimate and truth")
    p.add_argument("--plot", type=Path, default=None, help="estimate and truth over time")
    p.set_defaults(func=_live)

    p = cmds.add_parser("import", help="a real recording (CSV directory or ROS bag) → run file")
    p.add_argument("source", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--object", default="unknown")
    p.add_argument("--diameter-m", dest="diameter_m", type=float, default=None)
    p.add_argument("--run-index", type=int, default=0)
    p.add_argument("--pressure", nargs="*", default=[], help="bag pressure topics, per module")
    p.add_argument("--imu", nargs="*", default=[], help="bag IMU topics, per module")
    p.add_argument("--mag", nargs="*", default=[], help="bag magnetic-field topics, per module")
    p.add_argument("--angle", default="/camera/angle", help="bag camera-angle topic")
    p.add_argument("--angle-in-degrees", action="store_true")
    p.add_argument("--reorder", action="store_true",
                   help="sort out-of-order timestamps and drop repeated ones (else an error)")
    p.set_defaults(func=_import)
