"""Where the operator's turns leave the held cylinder: its yaw, height and shift across the grasp.

Simulates one dataset run (the rig of ``drake-tacto pose dataset``) once per value of the
operator hand's translational stiffness, reads the object's true pose (not the sensors) and
prints, over the held phase: the yaw's std, the object's height drift (peak to peak), and
how closely its shift across the grasp (world y) follows the yaw. With a loose hand the
object sinks through the grasp each time a turn slips, and the modules' pressures follow its
height as much as its yaw.

Usage::

    python scripts/pose_grasp_probe.py --force-stiffness 200 1000 \\
        --out docs/figures/pose_grasp_probe.png
"""

import argparse
import dataclasses
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from pydrake.systems.analysis import Simulator  # noqa: E402

from drake_tacto.io import atomic_write  # noqa: E402
from drake_tacto.learning.pose.generate import (  # noqa: E402
    OBJECTS,
    GenerateConfig,
    _object_scenario,
    build_rig,
)


def probe(config: GenerateConfig, object_name: str, seed: int, duration_s: float,
          force_stiffness_N_m: float) -> dict[str, np.ndarray]:
    """Object pose over one run with the hand's translational stiffness replaced."""
    scenario = _object_scenario(config, object_name)
    scale = force_stiffness_N_m / scenario.operator.force_stiffness_N_m
    operator = dataclasses.replace(
        scenario.operator, force_stiffness_N_m=force_stiffness_N_m,
        force_damping_Ns_m=scenario.operator.force_damping_Ns_m * scale)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1, 0x5EED]))
    rig = build_rig(config, object_name, rng, device_seed=seed, duration_s=duration_s,
                    hand=operator)
    simulator = Simulator(rig.builder.Build())
    simulator.AdvanceTo(rig.duration_s)
    t, yaw, p_WO = rig.object_track(simulator.get_context())
    counts = [rig.logger.baro_array(m) for m in range(len(rig.scene.scenario.modules))]
    return {"t_s": t, "yaw_rad": yaw, "p_WO_m": p_WO, "baro": counts,
            "modules": list(rig.scene.scenario.modules)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--object", default="cylinder_65", choices=sorted(OBJECTS))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=20.0, help="simulated time [s]")
    p.add_argument("--force-stiffness", type=float, nargs="+", default=[200.0, 1000.0],
                   help="hand translational stiffness values to compare [N/m]")
    p.add_argument("--out", type=Path, default=None, help="figure (png)")
    args = p.parse_args()
    config = GenerateConfig()
    runs = {k: probe(config, args.object, args.seed, args.duration, k)
            for k in args.force_stiffness}
    for k, r in runs.items():
        held = r["t_s"] >= config.grasp.settle_s
        yaw, p_WO = r["yaw_rad"][held], r["p_WO_m"][:, held]
        print(f"hand {k:g} N/m: yaw std {yaw.std():.3f} rad, height drift "
              f"{1000 * np.ptp(p_WO[2]):.1f} mm, shift across the grasp (y) std "
              f"{1000 * p_WO[1].std():.2f} mm, corr(y, yaw) {np.corrcoef(p_WO[1], yaw)[0, 1]:+.2f}")
    if args.out is None:
        return
    fig, ax = plt.subplots(3 + len(runs), 1, figsize=(10, 3 + 2 * (3 + len(runs))), sharex=True)
    for k, r in runs.items():
        ax[0].plot(r["t_s"], r["yaw_rad"], label=f"{k:g} N/m")
        ax[1].plot(r["t_s"], 1000 * (r["p_WO_m"][2] - r["p_WO_m"][2, 0]), label=f"{k:g} N/m")
        ax[2].plot(r["t_s"], 1000 * r["p_WO_m"][1], label=f"{k:g} N/m")
    ax[0].set_ylabel("object yaw [rad]")
    ax[1].set_ylabel("object height\nchange [mm]")
    ax[2].set_ylabel("shift across\nthe grasp (y) [mm]")
    ax[0].legend(title="operator hand")
    for i, (k, r) in enumerate(runs.items()):
        a = ax[3 + i]
        for name, b in zip(r["modules"], r["baro"], strict=True):
            a.plot(b[:, 0], b[:, 1], lw=0.6, label=name.removeprefix("module_"))
        a.set_ylabel(f"barometer counts\n(hand {k:g} N/m)")
        a.legend(fontsize=7, ncol=4)
    ax[-1].set_xlabel("time [s]")
    fig.suptitle(f"{args.object}, seed {args.seed}: one dataset run, true object pose")
    fig.tight_layout()
    atomic_write(args.out, lambda f: fig.savefig(f, format="png", dpi=110))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
