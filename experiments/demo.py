"""The one command to try hgd-jax: a test object, a human demonstration, task-oriented grasps.

    python -m experiments.demo [--params P.npz] [--category mug --task use] [--out demo.png]
    python -m experiments.demo --from-camera [options of experiments.camera_demo]

Loads the shipped checkpoint (``hgd_jax.load_pretrained()`` when it exists, else
``--params``, else an untrained model with a loud warning), builds a built-in test
object and its synthetic demonstration (:mod:`hgd_jax.demos`), samples task-oriented
grasps with guided diffusion (:func:`hgd_jax.api.sample`), checks them in simulation
(MJX on a GPU, plain MuJoCo on a CPU by default), scores task compliance
(:mod:`hgd_jax.metrics`), prints what happened and writes a PNG.  Defaults finish in about
a minute on a 2-core CPU (small schedule; ``--sampler paper`` for the paper's).

``--from-camera`` runs the camera-to-robot chain instead (:mod:`experiments.camera_demo`:
a rendered depth view with a demonstration in the camera frame -> object frame -> sampling
-> registration of the object in a new pose -> grasps in the robot frame -> simulated check);
the other options then are those of that module.
"""
from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments import cli
from hgd_jax import api, metrics, viz
from hgd_jax.demos import generate_demo, task_part
from hgd_jax.hand import mano as mano_lib
from hgd_jax.hand.builtin import builtin_hand
from hgd_jax.objects import make_object
from hgd_jax.objects.pointcloud import sample_surface


def main(argv=None) -> dict:
    args = sys.argv[1:] if argv is None else list(argv)
    if "--from-camera" in args:
        from experiments import camera_demo
        return camera_demo.main([x for x in args if x != "--from-camera"])
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--from-camera", action="store_true",
                    help="run the camera-to-robot chain (experiments.camera_demo; its options follow)")
    cli.add_params_arguments(ap, "checkpoint (.npz); default load_pretrained / untrained")
    ap.add_argument("--category", default="knife")
    ap.add_argument("--task", default="use", choices=("use", "hold", "liftup", "handover"))
    ap.add_argument("--object-seed", type=int, default=2_000_000, help="test-split instance seed")
    ap.add_argument("--num-grasps", type=int, default=8)
    cli.add_sampler_argument(ap, "small", choices=("paper", "small"))
    ap.add_argument("--sim", choices=("auto", "mjx", "reference"), default="auto",
                    help="auto: MJX on a GPU, plain MuJoCo on a CPU (MJX compiles slowly there)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="demo.png")
    a = ap.parse_args(args)

    t_all = time.perf_counter()
    if a.sim == "auto":
        a.sim = "reference" if jax.default_backend() == "cpu" else "mjx"
    params, cfg, src = cli.load_model(a.params, "dit", small=False, seed=a.seed)
    obj = make_object(a.category, a.object_seed)
    tp = task_part(a.category, a.task)
    hand = builtin_hand()
    print(f"object {obj.name} (parts {', '.join(obj.parts)}); task {a.task} -> part {tp.part!r} ({tp.approach})")
    t0 = time.perf_counter()
    demo = generate_demo(obj, a.task, a.seed, model=hand)
    print(f"demonstration: penetration {demo.penetration * 1000:.1f} mm, {demo.num_contacts} contacts, "
          f"P_region on {tp.part}: {demo.region_on_part} ({time.perf_counter() - t0:.1f} s)")
    cloud = sample_surface(obj, 1024, seed=a.seed).points
    sc = api.SampleConfig(model=cfg, sampler=cli.sampler_config(a.sampler), select="best")
    mano = mano_lib.ManoParams(*(jnp.asarray(x) for x in demo.params))
    key = jax.random.PRNGKey(a.seed)
    k1, k2 = jax.random.split(key)
    t0 = time.perf_counter()
    api.sample(params, cloud, mano, key=k1, num_grasps=a.num_grasps, config=sc, hand=hand).grasps.block_until_ready()
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = api.sample(params, cloud, mano, key=k2, num_grasps=a.num_grasps, config=sc, hand=hand)
    res.grasps.block_until_ready()
    t_sample = time.perf_counter() - t0
    grasps = np.asarray(res.grasps)
    print(f"sampled {a.num_grasps} grasps in {t_sample:.3f} s (jitted; first call incl. compile {t_compile:.1f} s); "
          f"target source {'contacts' if int(res.source) == 0 else 'fallback'}")
    from hgd_jax import sim as sim_lib
    t0 = time.perf_counter()
    out = (sim_lib.check_grasps(obj, grasps) if a.sim == "mjx" else sim_lib.reference_check(obj, grasps)).outcome
    t_sim = time.perf_counter() - t0
    comp = metrics.task_compliance(obj, grasps, tp.part, np.asarray(res.target.rot))
    ok = metrics.task_success(np.asarray(out) == sim_lib.SUCCESS, comp.compliant)
    print(" #  loss   dist[cm] angle[deg]  sim          pads(part)        approach  task-success")
    for i in range(len(grasps)):
        pads = "/".join("-" if p < 0 else obj.parts[p] for p in comp.pad_parts[i])
        print(f"{i:2d} {float(res.loss[i]):6.3f} {100 * float(res.region_distance[i]):7.2f} "
              f"{np.degrees(float(res.angle[i])):9.1f}  {sim_lib.OUTCOME_NAMES[int(out[i])]:12s} {pads:17s} "
              f"{np.degrees(comp.angle[i]):6.1f}   {bool(ok[i])}")
    print(f"simulation {t_sim:.1f} s ({a.sim}); task-oriented success {100 * ok.mean():.0f} % "
          f"(sim {100 * np.mean(np.asarray(out) == 0):.0f} %, compliant {100 * comp.compliant.mean():.0f} %)")
    hv = np.asarray(mano_lib.forward(hand, mano).vertices)
    cl = sample_surface(obj, 1024, seed=a.seed)
    colors = [viz.OUTCOME_COLORS[0] if s else viz.OUTCOME_COLORS[1] for s in ok]
    viz.plot_scene(a.out, cl.points, cl.parts, cl.part_names, hv, grasps, colors, np.asarray(res.target.point),
                   np.asarray(res.target.rot), title=f"{obj.name} / {a.task} -> {tp.part} (checkpoint: {src})")
    print(f"picture: {a.out}  (green = task-oriented success, red = not); total {time.perf_counter() - t_all:.1f} s")
    return {"outcome": np.asarray(out), "compliant": comp.compliant, "success": ok, "png": a.out}


if __name__ == "__main__":
    main()
