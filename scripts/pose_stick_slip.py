"""How much of the held object's yaw the skins take up elastically, and how much slides.

Simulates one dataset-like run (the rig of ``drake-tacto pose dataset``: pressure grasp,
randomised operator), samples the object's yaw and every skin's deflection on its mount
(the compliant structure's in-plane shear [mm] and twist about the skin normal [rad]; true states, not
sensor readings) and prints:

- the elastic share: std of the in-plane shear over (object radius x std of the yaw), i.e.
  the fraction of the contact's tangential travel that the skin follows;
- how well the 12 deflections predict the yaw linearly, fitted on the first half of the run
  and scored on the second (a stationary elastic map would score near 1).

Usage::

    python scripts/pose_stick_slip.py --object cylinder_65 --seed 3 --duration 12 \\
        --out docs/figures/pose_stick_slip.png
"""

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from pydrake.math import RollPitchYaw  # noqa: E402
from pydrake.systems.analysis import Simulator  # noqa: E402

from drake_tacto.io import atomic_write  # noqa: E402
from drake_tacto.learning.pose.generate import OBJECTS, GenerateConfig, build_rig  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--object", default="cylinder_65", choices=sorted(OBJECTS))
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--duration", type=float, default=12.0, help="simulated time [s]")
    p.add_argument("--out", type=Path, default=None, help="figure (png)")
    args = p.parse_args()

    config = GenerateConfig()
    rig = build_rig(config, args.object, np.random.default_rng(args.seed),
                    duration_s=args.duration, device_seed=0)
    simulator = Simulator(rig.builder.Build())
    simulator.Initialize()
    plant = rig.scene.plant
    context = plant.GetMyContextFromRoot(simulator.get_context())
    body = plant.GetBodyByName("body", rig.scene.instances["object"])
    names = [plant.GetModelInstanceName(m.instance) for m in rig.scene.modules]
    skins = [(plant.GetFrameByName("skin_rest", m.instance),
              plant.GetBodyByName(m.skin_body_name, m.instance).body_frame())
             for m in rig.scene.modules]

    t_s = np.arange(config.grasp.settle_s, args.duration, 0.02)
    yaw, deflection = [], []
    for t in t_s:
        simulator.AdvanceTo(t)
        yaw.append(RollPitchYaw(plant.EvalBodyPoseInWorld(context, body).rotation()).yaw_angle())
        row = []
        for rest, skin in skins:
            X_RS = plant.CalcRelativeTransform(context, rest, skin)
            row += [*(1e3 * X_RS.translation()[:2]), RollPitchYaw(X_RS.rotation()).yaw_angle()]
        deflection.append(row)
    yaw_rad, d = np.asarray(yaw), np.asarray(deflection)

    radius_mm = 1e3 * OBJECTS[args.object] / 2
    print(f"{args.object}, seed {args.seed}: yaw std {yaw_rad.std():.3f} rad "
          f"(range {yaw_rad.min():+.3f} .. {yaw_rad.max():+.3f}); "
          f"tangential travel std {radius_mm * yaw_rad.std():.2f} mm")
    for i, name in enumerate(names):
        shear_mm = np.sqrt(d[:, 3 * i].var() + d[:, 3 * i + 1].var())
        print(f"  {name}: in-plane shear std {shear_mm:.3f} mm "
              f"(elastic share {shear_mm / (radius_mm * yaw_rad.std()):.1%}), "
              f"twist std {d[:, 3 * i + 2].std():.4f} rad")
    half = len(yaw_rad) // 2
    A = np.c_[d, np.ones(len(d))]
    coef, *_ = np.linalg.lstsq(A[:half], yaw_rad[:half], rcond=None)
    r_in = yaw_rad[:half] - A[:half] @ coef
    r_out = yaw_rad[half:] - A[half:] @ coef
    print(f"  linear map from the 12 deflections to the yaw: R2 {1 - r_in.var() / yaw_rad[:half].var():.3f}"
          f" on the half it was fitted on, {1 - r_out.var() / yaw_rad[half:].var():.3f} on the other")

    if args.out is not None:
        fig, ax = plt.subplots(3, 1, figsize=(8, 6.5), sharex=True)
        ax[0].plot(t_s, yaw_rad, "k")
        ax[0].set_ylabel("object yaw [rad]")
        for i, name in enumerate(names):
            shear = d[:, 3 * i:3 * i + 2]
            k = int(np.argmax(shear.std(axis=0)))
            ax[1].plot(t_s, shear[:, k], label=name)
            ax[2].plot(t_s, d[:, 3 * i + 2], label=name)
        ax[1].set_ylabel("skin shear [mm]")
        ax[2].set_ylabel("skin twist [rad]")
        ax[2].set_xlabel("time [s]")
        ax[1].legend(fontsize=7, ncol=2)
        ax[0].set_title(f"{args.object}: the skins hold the shear of the last move, not the yaw")
        fig.tight_layout()
        atomic_write(args.out, lambda f: fig.savefig(f, format="png", dpi=100))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
