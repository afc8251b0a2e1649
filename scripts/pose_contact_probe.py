"""Where the chapter 2 rig's contacts sit on each tactile module's skin during a run.

Builds the rig of ``pose dataset``'s run 0 (its operator draws, with the given object),
simulates it and, every ``--every`` seconds, prints each hydroelastic contact on a module's
skin: the contact surface's centroid in the skin frame S (x, y along the surface, z its
outward normal; the skin box is 20.8 x 19.6 mm, its contact face at z = 5 mm), the contact
force's magnitude and the other body's model. A contact near x = ±10 mm is on the skin's
edge, not its face.

Usage::

    python scripts/pose_contact_probe.py cylinder_57 --until 10
"""

import argparse

import numpy as np
from pydrake.systems.analysis import Simulator

from drake_tacto.learning.pose.generate import GenerateConfig, build_rig


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("object", help="object model, e.g. cylinder_57")
    p.add_argument("--until", type=float, default=10.0, help="simulated time [s]")
    p.add_argument("--every", type=float, default=0.5, help="print period [s]")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    config = GenerateConfig(frames=int((args.until - 1.0) * 30))
    rng = np.random.default_rng(np.random.SeedSequence([args.seed, 0, 0x5EED]))  # run 0
    rig = build_rig(config, args.object, rng, device_seed=args.seed)
    plant = rig.scene.plant
    simulator = Simulator(rig.builder.Build())
    simulator.Initialize()
    plant_context = plant.GetMyContextFromRoot(simulator.get_context())
    skins = {plant.GetBodyByName("skin", plant.GetModelInstanceByName(m)).index(): m
             for m in rig.scene.scenario.modules}
    for t in np.arange(config.grasp.settle_s, args.until + 1e-9, args.every):
        simulator.AdvanceTo(t)
        results = plant.get_contact_results_output_port().Eval(plant_context)
        inspector = plant.get_geometry_query_input_port().Eval(plant_context).inspector()
        rows = []
        for i in range(results.num_hydroelastic_contacts()):
            info = results.hydroelastic_contact_info(i)
            surface = info.contact_surface()
            bodies = [plant.GetBodyFromFrameId(inspector.GetFrameId(g))
                      for g in (surface.id_M(), surface.id_N())]
            for skin, other in ((bodies[0], bodies[1]), (bodies[1], bodies[0])):
                if skin.index() not in skins:
                    continue
                partner = plant.GetModelInstanceName(other.model_instance())
                X_WS = plant.EvalBodyPoseInWorld(plant_context, skin)
                p_SC_mm = 1e3 * (X_WS.inverse() @ surface.centroid())
                force_N = np.linalg.norm(info.F_Ac_W().translational())
                rows.append(f"{skins[skin.index()]} ({p_SC_mm[0]:.1f}, {p_SC_mm[1]:.1f}, "
                            f"{p_SC_mm[2]:.1f}) mm {force_N:.2f} N from {partner}")
        rows += ["point contact"] * results.num_point_pair_contacts()
        print(f"t = {t:.2f} s: " + "; ".join(sorted(rows)), flush=True)


if __name__ == "__main__":
    main()
