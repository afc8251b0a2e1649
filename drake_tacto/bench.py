"""Real-time factors of every scene, bare plant against plant with all sensing systems.

Both configurations of a scene run the scene's own input profiles, interleaved, in one
process pinned to one core; the figure is the best of ``repeats`` runs (the least disturbed
by other work on a shared machine, as timeit does), the median is reported beside it. Results replace
the ``sim`` section of BENCHMARKS.md (other sections are left alone).
"""

import os
import platform
import statistics
import time
from pathlib import Path

from pydrake.systems.analysis import Simulator

from drake_tacto import DIAGRAMS_DIR
from drake_tacto.io import write_atomically
from drake_tacto.scene import load_scenario
from drake_tacto.simulate import build_driven_diagram

SCENES = ("arm_cuboid", "gripper_cylinder")


def time_run(scene_name: str, *, sensors: bool, duration_s: float, seed: int = 0) -> float:
    """Wall time [s] of simulating ``duration_s`` of a scene (build and warm-up excluded)."""
    scenario = load_scenario(DIAGRAMS_DIR / f"{scene_name}.yaml")
    diagram, _ = build_driven_diagram(scenario, seed=seed, sensors=sensors)
    simulator = Simulator(diagram)
    simulator.Initialize()
    warm_up = 0.25  # past the first sensor blocks: numba kernels loaded, caches warm
    simulator.AdvanceTo(warm_up)
    start = time.perf_counter()
    simulator.AdvanceTo(warm_up + duration_s)
    return time.perf_counter() - start


def replace_section(path: Path, name: str, body: str) -> None:
    """Replace the text between ``<!-- name:begin -->`` and ``<!-- name:end -->`` in ``path``."""
    begin, end = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
    text = path.read_text() if path.exists() else "# Benchmarks\n"
    block = f"{begin}\n{body.rstrip()}\n{end}"
    if begin in text and end in text:
        head, rest = text.split(begin, 1)
        text = head + block + rest.split(end, 1)[1]
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    write_atomically(path, text)


def run_benchmarks(*, duration_s: float = 3.0, repeats: int = 3,
                   out: str | Path = "BENCHMARKS.md") -> dict[str, dict[str, float]]:
    """Measure and write the table; returns {scene: {"bare": rtf, "full": rtf, ...}}."""
    load = os.getloadavg()[0]
    pinned = hasattr(os, "sched_setaffinity")
    if pinned:
        cores = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {min(cores)})
    results: dict[str, dict[str, float]] = {}
    try:
        for name in SCENES:
            times: dict[str, list[float]] = {"bare": [], "full": []}
            for _ in range(repeats):
                for key in times:
                    times[key].append(
                        time_run(name, sensors=key == "full", duration_s=duration_s))
            results[name] = {k: duration_s / min(v) for k, v in times.items()}
            results[name].update({f"{k}_median": duration_s / statistics.median(v)
                                  for k, v in times.items()})
    finally:
        if pinned:
            os.sched_setaffinity(0, cores)
    rows = ["| scene | real-time factor, bare plant | with tactile sensors + Madgwick | "
            "sensing overhead | (medians: bare, sensing, overhead) |", "|---|---|---|---|---|"]
    for name, r in results.items():
        overhead = r["bare"] / r["full"] - 1.0
        med = r["bare_median"] / r["full_median"] - 1.0
        rows.append(f"| {name} | {r['bare']:.2f} | {r['full']:.2f} | {100 * overhead:+.1f}% | "
                    f"{r['bare_median']:.2f}, {r['full_median']:.2f}, {100 * med:+.1f}% |")
    body = "\n".join([
        "## Simulation speed (`drake-tacto bench`)",
        "",
        f"One core, {duration_s:g} s of each scene's default profile, best of {repeats} "
        f"interleaved runs (medians in the last column); "
        f"{platform.processor() or platform.machine()}, {time.strftime('%Y-%m-%d')}, "
        f"load average before the run {load:.2f}.",
        "Targets: sensing overhead at most 15%; the arm scene at least 5x real time.",
        "",
        *rows,
    ])
    replace_section(Path(out), "sim", body)
    print(body)
    return results
