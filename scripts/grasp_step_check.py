"""Do grasp outcomes depend on the arm scene's plant step? → the ``grasp-steps`` section of
BENCHMARKS.md.

Runs one baseline policy of ``drake-tacto grasp evaluate`` (default: the random search,
whose off-centre landings on the cuboid are the most sensitive to contact transients) on
the same seeds in copies of ``diagrams/arm_cuboid.yaml`` that differ only in
``time_step_s`` and ``tactile.skin.compliance``, and tabulates the outcomes.

    python scripts/grasp_step_check.py [--episodes 100] [--seed 700000] [--method random]
"""

import argparse
import collections
import re
import tempfile
import time
from pathlib import Path

from drake_tacto import DIAGRAMS_DIR
from drake_tacto.bench import replace_section
from drake_tacto.learning.grasp import make_env
from drake_tacto.learning.grasp_eval import RandomSearch, ScriptedTactile, run_episode

VARIANTS = (("0.001", "bushing"), ("0.001", "springs"), ("0.0025", "springs"), ("0.005", "springs"))


def scene_variant(directory: Path, time_step_s: str, compliance: str) -> Path:
    """A copy of arm_cuboid.yaml with another plant step and skin compliance."""
    text = (DIAGRAMS_DIR / "arm_cuboid.yaml").read_text()
    text = re.sub(r"(?m)^time_step_s: .*$", f"time_step_s: {time_step_s}", text)
    text = re.sub(r"skin: \{compliance: \w+\}", f"skin: {{compliance: {compliance}}}", text)
    path = directory / f"arm_cuboid_{time_step_s}_{compliance}.yaml"
    path.write_text(text)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=700000)
    parser.add_argument("--method", choices=("random", "scripted"), default="random")
    parser.add_argument("--out", type=Path, default=Path("BENCHMARKS.md"))
    args = parser.parse_args()
    seeds = range(args.seed, args.seed + args.episodes)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for time_step_s, compliance in VARIANTS:
            env = make_env({"scene": str(scene_variant(Path(tmp), time_step_s, compliance))})
            policy = RandomSearch() if args.method == "random" else ScriptedTactile()
            start = time.perf_counter()
            results = [run_episode(env, policy, s) for s in seeds]
            wall = time.perf_counter() - start
            env.close()
            fails = collections.Counter(r["reason"] for r in results if not r["success"])
            attempts = sum(r["attempts"] for r in results)
            rows.append(f"| {1e3 * float(time_step_s):g} ms, {compliance} | "
                        f"{sum(r['success'] for r in results)} / {len(results)} | "
                        f"{', '.join(f'{k} {v}' for k, v in sorted(fails.items())) or '—'} | "
                        f"{attempts / wall:.2f} |")
            print(rows[-1], flush=True)
    body = "\n".join([
        "## Grasp outcomes against the plant step (`python scripts/grasp_step_check.py`)",
        "",
        f"The {args.method} search of `grasp evaluate` on seeds {seeds.start}–{seeds.stop - 1} "
        f"in copies of arm_cuboid that differ only in plant step and skin compliance "
        f"({time.strftime('%Y-%m-%d')}, one process, the other core busy).",
        "",
        "| plant step, skin compliance | successes | failures | attempts/s |",
        "|---|---|---|---|",
        *rows,
    ])
    replace_section(args.out, "grasp-steps", body)
    print(body)


if __name__ == "__main__":
    main()
