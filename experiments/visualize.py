"""Object cloud, demonstrating hand and generated grasps -> PNG and GLB / PLY scene.

    python -m experiments.visualize --category knife --task handover --out /tmp/knife.png --scene /tmp/knife.glb
    python -m experiments.visualize --demos DIR --index 3 --grasps result.npy ...
    python -m experiments.visualize --category mug --task use --sampler paper --out docs/figures/sample.png

Grasps come from ``--grasps`` (a .npy of (G, 4, 4) poses, object frame, metres), or are
sampled with ``--params`` / the shipped or an untrained model (``--num-grasps``, 0 for
none; sorted by guidance loss).  Each grasp is checked in simulation (``--sim``: plain
MuJoCo on a CPU, MJX on a GPU, ``none`` to skip) and drawn in its outcome's colour.  The
PNG is drawn with matplotlib (Agg, :func:`hgd_jax.viz.plot_scene`: the hand as a surface,
grippers with their approach and closing axes, a legend), the scene written with trimesh
(``.glb`` or ``.ply``, by extension).  The interactive counterpart: ``python -m experiments.view``.
"""
from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from experiments import cli
from hgd_jax import api, viz
from hgd_jax.demos import generate_demo, read_demo_set, task_part
from hgd_jax.hand import mano as mano_lib
from hgd_jax.hand.builtin import builtin_hand
from hgd_jax.objects import make_object
from hgd_jax.objects.pointcloud import sample_surface


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--category", default="mug")
    ap.add_argument("--task", default="use", choices=("use", "hold", "liftup", "handover"))
    ap.add_argument("--object-seed", type=int, default=2_000_000)
    ap.add_argument("--demos", default=None, help="demo-set directory (use its --index-th demonstration)")
    ap.add_argument("--index", type=int, default=0)
    ap.add_argument("--grasps", default=None, help=".npy of (G, 4, 4) grasp poses")
    cli.add_params_arguments(ap, "checkpoint (.npz); default load_pretrained / untrained")
    ap.add_argument("--num-grasps", type=int, default=4, help="grasps to sample when --grasps is not given")
    cli.add_sampler_argument(ap, "small", choices=("paper", "small", "tiny"))
    ap.add_argument("--sim", default="auto", choices=("auto", "reference", "mjx", "none"),
                    help="outcome colours from a simulated check: auto = plain MuJoCo on a CPU, MJX on a GPU")
    ap.add_argument("--views", default="iso,top", help="comma-separated viewpoints: iso, top, front, side")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="visualize.png")
    ap.add_argument("--scene", default=None, help=".glb or .ply scene path")
    a = ap.parse_args(argv)

    hand = builtin_hand()
    if a.demos:
        rec = read_demo_set(a.demos)[a.index]
        obj = make_object(rec.spec.category, rec.spec.object_seed)
        params, task, part = rec.params, rec.spec.task, rec.part
    else:
        obj = make_object(a.category, a.object_seed)
        d = generate_demo(obj, a.task, a.seed, model=hand)
        params, task, part = d.params, a.task, task_part(a.category, a.task).part
    mano = mano_lib.ManoParams(*(jnp.asarray(x) for x in params))
    cl = sample_surface(obj, 1024, seed=a.seed)
    grasps = np.zeros((0, 4, 4))
    target = None
    if a.grasps:
        grasps = np.load(a.grasps).reshape(-1, 4, 4)
    elif a.num_grasps > 0:
        p, cfg, _ = cli.load_model(a.params, "dit", small=False, seed=a.seed)
        sc = api.SampleConfig(model=cfg, sampler=cli.sampler_config(a.sampler), select="best")
        r = api.sample(p, cl.points, mano, key=jax.random.PRNGKey(a.seed), num_grasps=a.num_grasps, config=sc,
                       hand=hand)
        grasps, target = np.asarray(r.grasps), r.target
    if target is None:
        from hgd_jax.hand.targets import demo_to_target
        target = demo_to_target(mano, jnp.asarray(cl.points), model=hand)
    outcomes = None
    if len(grasps) and a.sim != "none":
        from hgd_jax import sim
        kind = a.sim if a.sim != "auto" else ("reference" if jax.default_backend() == "cpu" else "mjx")
        res = sim.reference_check(obj, grasps) if kind == "reference" else sim.check_grasps(obj, grasps)
        outcomes = np.asarray(res.outcome)
        print("simulated outcomes (" + kind + "): " + ", ".join(sim.OUTCOME_NAMES[int(o)] for o in outcomes))
    out = mano_lib.forward(hand, mano)
    png = viz.plot_scene(a.out, cl.points, cl.parts, cl.part_names, np.asarray(out.vertices), grasps,
                         target_point=np.asarray(target.point), target_rot=np.asarray(target.rot),
                         title=f"{obj.name} / {task} -> {part}", views=tuple(a.views.split(",")),
                         hand_faces=np.asarray(hand.faces), outcomes=outcomes)
    print(f"picture: {png}")
    scene_path = None
    if a.scene:
        colors = None if outcomes is None else [viz.OUTCOME_COLORS[int(o)] for o in outcomes]
        scene = viz.make_scene(obj, hand_vertices=np.asarray(out.vertices), hand_faces=np.asarray(hand.faces),
                               grasps=grasps, grasp_colors=colors)
        scene_path = viz.save_scene(a.scene, scene)
        print(f"scene: {scene_path}")
    return {"png": png, "scene": scene_path, "grasps": grasps, "outcomes": outcomes}


if __name__ == "__main__":
    main()
