"""The ``drake-tacto`` command line."""

import argparse
import importlib
import sys
from pathlib import Path

from drake_tacto.scene import SceneError, load_scenario

#: Experiment modules that add their subcommands: each has ``register(subparsers)`` adding
#: one parser (``pose``, ``grasp``, ``extract``) whose sub-subcommands set ``func``.
EXPERIMENT_CLIS: tuple[str, ...] = (
    "drake_tacto.learning.pose.cli",
    "drake_tacto.learning.grasp_cli",
    "drake_tacto.learning.extract_cli",
)


def _cmd_simulate(args: argparse.Namespace) -> int:
    from drake_tacto.simulate import simulate

    scenario = load_scenario(args.scene)
    summary, _, _ = simulate(scenario, duration_s=args.duration, seed=args.seed,
                             html=args.html, svg=args.svg, source=str(args.scene))
    if args.html:
        print(f"wrote {args.html}")
    if args.svg:
        print(f"wrote {args.svg}")
    print(summary.line())
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from drake_tacto.bench import run_benchmarks

    run_benchmarks(duration_s=args.duration, out=args.out, repeats=args.repeats)
    return 0


def make_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand."""
    parser = argparse.ArgumentParser(
        prog="drake-tacto",
        description="Simulate Drake scenes with compliant tactile modules, and run the thesis' "
                    "three experiments on them.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("simulate", help="simulate a scene file, optionally record a replay")
    p.add_argument("scene", type=Path, help="scene file (diagrams/*.yaml)")
    p.add_argument("--duration", type=float, default=None,
                   help="simulated time [s] (default: the scene's duration_s)")
    p.add_argument("--seed", type=int, default=0, help="sensor noise seed")
    p.add_argument("--html", type=Path, default=None, help="write a self-contained HTML replay")
    p.add_argument("--svg", type=Path, default=None, help="write the Diagram's Graphviz picture")
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("bench", help="real-time factors of every scene → BENCHMARKS.md")
    p.add_argument("--duration", type=float, default=3.0, help="simulated time per run [s]")
    p.add_argument("--repeats", type=int, default=3, help="runs per configuration (the best is reported, the median beside it)")
    p.add_argument("--out", type=Path, default=Path("BENCHMARKS.md"))
    p.set_defaults(func=_cmd_bench)

    for module_name in EXPERIMENT_CLIS:
        importlib.import_module(module_name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``drake-tacto`` console command."""
    args = make_parser().parse_args(argv)
    try:
        return args.func(args)
    except (SceneError, ValueError, FileNotFoundError) as err:
        print(f"drake-tacto: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
