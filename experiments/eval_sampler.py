"""Unguided grasps checked in simulation: the procedural test split (the paper's DiT vs MLP
table), any folder of meshes, or the real-mesh validation set.

    python -m experiments.eval_sampler --small                         # CPU smoke run
    python -m experiments.eval_sampler --params runs/dit/params.npz --params-mlp runs/mlp/params.npz \
        --objects-per-category 4 --grasps 32 --out experiments/results/eval_sampler.json
    python -m experiments.eval_sampler --meshes DIR [--units mm | --scale S] [--grasps 32] [--max-objects K]
    python -m experiments.eval_sampler --real-val --grasps 16           # hgd_jax.objects.real_meshes

Mesh modes (``--meshes`` / ``--real-val``, :func:`run_meshes`): every OBJ / STL / PLY / GLB / GLTF /
OFF file of the folder, loaded as :func:`hgd_jax.objects.mesh_io.load_mesh` loads it (metres,
centred on its bounding box; ``--units`` or ``--scale`` converts the file's units), or the
world's split "real_val".  Per object: a cloud sampled on the mesh's own surface
(:func:`hgd_jax.objects.sample_mesh_surface`), unguided grasps of one DiT (default
``hgd_jax.load_pretrained()``), the simulated object from :func:`hgd_jax.sim.from_trimesh`
(CoACD hulls cached under ``--cache-dir``), each grasp checked by the MJX protocol on a GPU or
its plain-MuJoCo reference on the CPU (``--labeller auto``).  Writes a per-object table
(success, collision, no contact, slipped, unstable %) as JSON and markdown, a summary line and a
picture of the best and worst objects (grasps on the cloud, coloured by outcome).  Each
object's result is written (atomically) under ``--work-dir`` as it finishes, keyed by the
settings and the mesh's sha256, so a rerun skips finished objects.  Unreadable files and meshes
whose longest side after scaling lies outside ``MIN_SIZE_M``..``MAX_SIZE_M`` are named and
skipped (``--strict``: exit 2 instead).

Unguided sampling of N grasps per test object (the paper's sampler: 70 levels x 2 steps +
50 refinement steps, prior initialisation), every grasp checked by the MJX protocol
(:mod:`hgd_jax.sim`).  Reports per backbone: simulated success rate, collision rate,
other outcome rates, diversity (mean pairwise distance of grasp centres [cm] and mean
pairwise symmetric rotation angle [deg] among the successful grasps of an object),
per-category success, sampling time; a bar plot per category and a markdown table.
The test split is never used for training or tuning.

Mesh modes, ``--init antipodal [--t-max T]``: each of an object's chains starts at one
antipodal candidate of its simulated object (the label shards' settings; an object with none is
skipped and named) and the schedule runs from diffusion time T (``SamplerConfig(t_max=T)``);
``--t-max 0`` checks the candidates themselves, the reference the DiT's refinement is held to.

Mesh modes, ``--candidates K``: K unguided grasps are sampled per object and the ``--grasps``
of them whose open hand is clearest of the cloud are checked (:func:`keep_clearest`: the
score ``clear_weight * penetration + empty_weight * empty`` of
:func:`hgd_jax.selection.clearance_terms` with :func:`hgd_jax.selection.default_knobs`'
weights, lowest first): what a user who keeps the best of K gets without a demonstration.

``--backbones dit`` evaluates only the DiT (default ``dit,mlp``: both, the MLP from
``--params-mlp`` or the shipped one).

``--collision-gamma G`` (default 0: the paper's unguided sampler): the chains also descend
``G * penetration`` (:func:`hgd_jax.diffusion.guidance.penetration`: the deepest cloud point
inside the open hand, metres) in the guidance's step sizes, with no demonstration: the
constraint terms are switched off (beta 0, tau_direct pi), so the cloud is the only guide.
"""
from __future__ import annotations

import argparse
import datetime
import functools
import json
import os
import re
import sys
import time
import zlib
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from experiments import cli
from hgd_jax import gripper
from hgd_jax.atomic import atomic_write_text
from hgd_jax.train import checkpoint
from hgd_jax.diffusion import guidance
from hgd_jax.nn import score_network as model_lib
from hgd_jax.diffusion import langevin as sampler_lib
from hgd_jax.diffusion import grasp_sampler as sampling
from hgd_jax.objects import make_object, object_split, sample_surface
from hgd_jax.objects.mesh_io import UNIT_SCALE
from hgd_jax.sim import cpu_deadlock
from hgd_jax.sim.config import config_record as sim_config_record

PAPER = {"dit": 80.65, "mlp": 71.35}
MESH_SUFFIXES = (".obj", ".stl", ".ply", ".glb", ".gltf", ".off")
# Longest bounding-box side a mesh may have after scaling, metres.  The Franka hand opens
# 8 cm (hgd_jax.gripper.MAX_OPENING) and its pads are 2 cm long: under 1 cm there is little
# to hold; over 50 cm the file is most likely in millimetres or centimetres.
MIN_SIZE_M, MAX_SIZE_M = 0.01, 0.5


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    cli.add_params_arguments(p, "DiT parameter file (default: the shipped checkpoint)",
                             mlp_help="MLP parameter file (default: the shipped one, if any)")
    p.add_argument("--backbones", default="dit,mlp",
                   help="comma-separated, of dit and mlp: which of the two the split mode evaluates (default both)")
    p.add_argument("--objects-per-category", type=int, default=4)
    p.add_argument("--categories", default="all")
    p.add_argument("--grasps", type=int, default=32, help="grasps sampled per object")
    p.add_argument("--points", type=int, default=None,
                   help="cloud points (default 1024; mesh modes: the model's training cloud size)")
    p.add_argument("--objects-per-call", type=int, default=32, help="objects vmapped in one sampling call")
    p.add_argument("--small", action="store_true", help="CPU smoke: 2 categories x 1 object, 4 grasps, short schedule; "
                                                        "mesh modes: the small model (dit-small), paper schedule")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--collision-gamma", type=float, default=0.0, metavar="G",
                   help="also guide every chain by G * penetration of the cloud into the open hand [1/m] "
                        "(no demonstration; default 0: the paper's unguided sampler)")
    p.add_argument("--labeller", choices=["auto", "mjx", "mujoco"], default="auto",
                   help="auto: MJX on a GPU, plain MuJoCo on the CPU (same protocol)")
    cli.add_sim_set_argument(p)
    p.add_argument("--out", default=None, help="result JSON (default experiments/results/eval_sampler.json; "
                                               "mesh modes: experiments/results/eval_meshes.json)")
    p.add_argument("--report", default=None, help="markdown table path (default: next to --out)")
    p.add_argument("--plot", default=None,
                   help="bar plot PNG (mesh modes: best and worst objects; default: next to --out)")
    m = p.add_argument_group("mesh modes: a folder of meshes or the real-mesh validation set")
    which = m.add_mutually_exclusive_group()
    which.add_argument("--meshes", default=None, metavar="DIR",
                     help=f"evaluate every mesh file of DIR ({', '.join(MESH_SUFFIXES)})")
    which.add_argument("--real-val", action="store_true",
                     help="evaluate the real-mesh validation set (the world's split 'real_val')")
    which.add_argument("--world-split", default=None, metavar="SPLIT",
                     help="evaluate the objects of a split of the training world (hgd_jax.objects.world: train, val, "
                          "test, val_families, test_families), each as the world builds it; --world-stride N takes "
                          "every N-th (the splits are ordered by family), --max-objects the first K of those")
    units = m.add_mutually_exclusive_group()
    units.add_argument("--scale", type=float, default=None, help="multiply file coordinates by S to get metres")
    units.add_argument("--units", choices=sorted(UNIT_SCALE), default=None,
                       help="the files' length unit (default: metres)")
    m.add_argument("--init", choices=["prior", "antipodal"], default="prior",
                   help="where the chains start: the noise prior (the paper), or each at one antipodal candidate "
                        "of the simulated object (hgd_jax.objects.sample_antipodal), the schedule from --t-max")
    m.add_argument("--t-max", type=float, default=1.0,
                   help="with --init antipodal: the schedule's first diffusion time (0: no sampling, the "
                        "candidates themselves are checked)")
    m.add_argument("--world-stride", type=int, default=1, metavar="N", help="with --world-split: every N-th object")
    m.add_argument("--candidates", type=int, default=None, metavar="K",
                   help="sample K grasps per object and check the --grasps clearest of the cloud (open-hand "
                        "penetration, a pad closing on nothing; hgd_jax.selection.clearance_terms)")
    m.add_argument("--max-objects", type=int, default=None, help="evaluate the first K meshes (sorted by name)")
    m.add_argument("--strict", action="store_true",
                   help="exit with status 2 on an unreadable, unusable or wrongly sized mesh instead of skipping it")
    m.add_argument("--cache-dir", default="data_cache/decomp", help="folder of cached convex decompositions")
    m.add_argument("--work-dir", default="data_cache/eval_meshes",
                   help="per-object results, kept for resuming (one folder per settings hash)")
    args = p.parse_args(argv)
    args.backbones = tuple(b for b in args.backbones.split(",") if b)
    if not args.backbones or set(args.backbones) - {"dit", "mlp"}:
        p.error(f"--backbones must name dit and/or mlp, got {','.join(args.backbones) or 'nothing'}")
    if not (np.isfinite(args.collision_gamma) and args.collision_gamma >= 0):
        p.error(f"--collision-gamma must be a finite number >= 0, got {args.collision_gamma}")
    mesh_mode = args.meshes is not None or args.real_val or args.world_split is not None
    if not 0 <= args.t_max <= 1:
        p.error(f"--t-max must be in [0, 1], got {args.t_max}")
    if args.t_max != 1.0 and args.init != "antipodal":
        p.error("--t-max needs --init antipodal")
    if args.world_stride < 1 or (args.world_stride != 1 and args.world_split is None):
        p.error("--world-stride must be >= 1 and needs --world-split")
    if args.candidates is not None:
        if not mesh_mode:
            p.error("--candidates needs --meshes or --real-val")
        if args.init != "prior":
            p.error("--candidates samples from the prior: drop --init antipodal")
        if args.candidates < args.grasps:
            p.error(f"--candidates ({args.candidates}) must be >= --grasps ({args.grasps})")
    if not mesh_mode:
        if args.init != "prior":
            p.error("--init needs --meshes or --real-val")
        for flag in ("scale", "units", "max_objects"):
            if getattr(args, flag) is not None:
                p.error(f"--{flag.replace('_', '-')} needs --meshes or --real-val")
        if args.strict:
            p.error("--strict needs --meshes or --real-val")
        args.points = 1024 if args.points is None else args.points
        args.out = args.out or "experiments/results/eval_sampler.json"
    else:
        if (args.real_val or args.world_split) and (args.scale is not None or args.units is not None):
            p.error("--scale / --units apply to --meshes; the world's objects are in metres already")
        if args.scale is not None and not (np.isfinite(args.scale) and args.scale > 0):
            p.error(f"--scale must be a finite number > 0, got {args.scale}")
        if args.max_objects is not None and args.max_objects < 1:
            p.error(f"--max-objects must be >= 1, got {args.max_objects}")
        if args.grasps < 1 or (args.points is not None and args.points < 1):
            p.error("--grasps and --points must be >= 1")
        args.out = args.out or "experiments/results/eval_meshes.json"
    return args


def unguided_sampler(model_cfg, sampler_cfg, num_grasps: int, collision_gamma: float = 0.0, init: str = "prior"):
    """(fn, knobs, guidance knobs, target) of demonstration-free sampling: the paper's unguided
    sampler, or with ``collision_gamma`` > 0 [1/m] the guided one whose only term is
    ``collision_gamma * penetration`` (beta 0 and tau_direct pi zero the constraint loss).
    ``init="pose"``: the chains start at the ``init_pose`` argument, one pose (4, 4) or one per
    chain (num_grasps, 4, 4)."""
    kn, tgt = sampler_lib.default_knobs(), sampling.identity_target()
    if collision_gamma == 0:
        return sampling.make_grasp_sampler(model_cfg, sampler_cfg, num_grasps, guided=False, init=init), kn, \
            guidance.default_knobs(), tgt
    gk = guidance.default_knobs(beta=0.0, tau_direct=float(np.pi), gamma=collision_gamma)
    return sampling.make_grasp_sampler(model_cfg, sampler_cfg, num_grasps, guided=True, collision=True,
                                       init=init), kn, gk, tgt


def load_backbones(args):
    from hgd_jax.train import pretrained
    out = {}
    for name, path in (("dit", args.params), ("mlp", args.params_mlp)):
        if name not in args.backbones:
            continue
        if path is None:
            path = pretrained.pretrained_path(f"{name}-small" if args.small else name)
            if not os.path.exists(path):
                if name == "dit" and not args.small:
                    raise SystemExit(f"no DiT parameters: pass --params (no shipped file at {path})")
                continue
        out[name] = checkpoint.load_params(path)[:2]
    if not out:
        print("warning: no parameters found; evaluating an untrained small model (smoke test only)",
              file=sys.stderr)
        cfg = model_lib.small_config()
        out["dit-untrained"] = (model_lib.init(jax.random.PRNGKey(0), cfg), cfg)
    return out


def _finite_mean(x: np.ndarray) -> float | None:
    """Mean of the finite entries (objects with at least two successes), None when there are none
    (JSON has no NaN)."""
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else None


def diversity(poses: np.ndarray, ok: np.ndarray) -> tuple[float, float]:
    """Mean pairwise grasp-centre distance [cm] and symmetric angle [deg] among successes."""
    p = poses[ok]
    if len(p) < 2:
        return float("nan"), float("nan")
    c = p[:, :3, 3] + 0.1034 * p[:, :3, 2]
    d = np.linalg.norm(c[:, None] - c[None], axis=-1)
    a = np.asarray(guidance.symmetric_angle(jnp.asarray(p[:, None, :3, :3]), jnp.asarray(p[None, :, :3, :3])))
    iu = np.triu_indices(len(p), 1)
    return float(d[iu].mean() * 100), float(np.degrees(a[iu]).mean())


def make_check(objs, labeller: str, cfg=None):
    """(check(obj_index, poses) -> outcome codes, labeller name) with SimConfig ``cfg`` (default when None)."""
    from hgd_jax import sim
    use_mjx = labeller == "mjx" or (labeller == "auto" and jax.devices()[0].platform != "cpu")
    if use_mjx:
        checker = sim.make_checker(objs, cfg)
        return lambda idx, poses: np.asarray(checker.check(idx, poses).outcome), "mjx"

    def ref(idx, poses):
        out = np.zeros(len(poses), np.int32)
        for o in np.unique(idx):
            sel = np.where(idx == o)[0]
            out[sel] = np.asarray(sim.reference_check(objs[o], poses[sel], cfg).outcome)
        return out
    return ref, "mujoco"


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.meshes is not None or args.real_val or args.world_split is not None:
        return run_meshes(args)
    from hgd_jax import sim
    if args.small:
        args.objects_per_category, args.grasps = 1, 4
        cats = ("mug", "knife") if args.categories == "all" else tuple(args.categories.split(","))
        sc = sampler_lib.SamplerConfig(num_levels=10, steps_per_level=2, refine_steps=5)
        args.points = min(args.points, 256)
    else:
        cats = None if args.categories == "all" else tuple(args.categories.split(","))
        sc = sampler_lib.SamplerConfig()
    inst = object_split("test", args.objects_per_category, cats)
    objs = [make_object(c, s) for c, s in inst]
    clouds = np.stack([sample_surface(o, args.points, seed=[args.seed, i]).points for i, o in enumerate(objs)])
    sim_cfg = sim.default_config(**cpu_deadlock.with_safe_chunk(args.sim_set))  # 128 on an affected CPU
    check, labeller = make_check(objs, args.labeller, sim_cfg)
    print(f"{len(objs)} test objects x {args.grasps} grasps; labeller {labeller}; device {jax.devices()[0].device_kind}",
          file=sys.stderr)
    results = {"device": jax.devices()[0].device_kind, "labeller": labeller, "sim_config": sim_config_record(sim_cfg),
               "grasps_per_object": args.grasps, "collision_gamma": args.collision_gamma,
               "objects": [f"{c}_{s}" for c, s in inst], "schedule": [sc.num_levels, sc.steps_per_level, sc.refine_steps],
               "backbones": {}}
    for name, (params, cfg) in load_backbones(args).items():
        fn, kn, gk, tgt = unguided_sampler(cfg, sc, args.grasps, args.collision_gamma)
        batched = jax.jit(jax.vmap(fn, in_axes=(None, 0, 0, None, None, None, None)))
        key = jax.random.PRNGKey(args.seed)
        poses, t_sample = [], 0.0
        for s in range(0, len(objs), args.objects_per_call):
            chunk = jnp.asarray(clouds[s:s + args.objects_per_call])
            key, sub = jax.random.split(key)
            keys = jax.random.split(sub, len(chunk))
            jax.block_until_ready(batched(params, chunk, keys, kn, tgt, gk, jnp.eye(4)))  # compile / warm
            t = time.perf_counter()
            out = jax.block_until_ready(batched(params, chunk, keys, kn, tgt, gk, jnp.eye(4)))
            t_sample += time.perf_counter() - t
            poses.append(np.asarray(out))
        poses = np.concatenate(poses)  # (O, G, 4, 4)
        idx = np.repeat(np.arange(len(objs)), args.grasps)
        outcome = check(idx, poses.reshape(-1, 4, 4)).reshape(len(objs), args.grasps)
        ok = outcome == sim.SUCCESS
        per_cat = {}
        for c in sorted({c for c, _ in inst}):
            m = np.array([ci == c for ci, _ in inst])
            per_cat[c] = float(ok[m].mean() * 100)
        div = np.array([diversity(poses[i], ok[i]) for i in range(len(objs))])
        rates = {n: float((outcome == k).mean() * 100) for k, n in enumerate(sim.OUTCOME_NAMES)}
        results["backbones"][name] = {
            "success_pct": float(ok.mean() * 100), "outcome_pct": rates,
            "diversity_centre_cm": _finite_mean(div[:, 0]), "diversity_angle_deg": _finite_mean(div[:, 1]),
            "per_category_success_pct": per_cat, "sampling_s_per_object": t_sample / len(objs),
            "paper_success_pct": PAPER.get(name),
        }
        print(f"{name}: success {ok.mean()*100:.1f}% collision {rates['collision']:.1f}% "
              f"({t_sample / len(objs) * 1e3:.1f} ms/object)", file=sys.stderr)
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    atomic_write_text(args.out, json.dumps(results, indent=1))
    write_report(results, args.report or os.path.splitext(args.out)[0] + ".md")
    plot(results, args.plot or os.path.splitext(args.out)[0] + ".png")
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


def _diversity_cell(b: dict) -> str:
    if b["diversity_centre_cm"] is None:  # no object with two successes
        return "-"
    return f"{b['diversity_centre_cm']:.1f} / {b['diversity_angle_deg']:.0f}"


def write_report(res: dict, path: str) -> None:
    lines = [f"Test split: {len(res['objects'])} objects x {res['grasps_per_object']} unguided grasps, "
             f"labeller {res['labeller']}, {res['device']}.", "",
             "| backbone | simulated success % | collision % | no contact % | slipped % | diversity (cm / deg) | ms per object | paper success % |",
             "|---|---|---|---|---|---|---|---|"]
    for n, b in res["backbones"].items():
        o = b["outcome_pct"]
        lines.append(f"| {n} | {b['success_pct']:.1f} | {o['collision']:.1f} | {o['no_contact']:.1f} | {o['slipped']:.1f} | "
                     f"{_diversity_cell(b)} | {b['sampling_s_per_object']*1e3:.1f} | "
                     f"{b['paper_success_pct'] if b['paper_success_pct'] else '-'} |")
    names = list(res["backbones"])
    cats = list(next(iter(res["backbones"].values()))["per_category_success_pct"])
    lines += ["", "| category | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for c in cats:
        lines.append(f"| {c} | " + " | ".join(f"{res['backbones'][n]['per_category_success_pct'][c]:.0f}" for n in names) + " |")
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def plot(res: dict, path: str) -> None:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    names = list(res["backbones"])
    cats = list(res["backbones"][names[0]]["per_category_success_pct"])
    x = np.arange(len(cats))
    fig, ax = plt.subplots(figsize=(max(6, 0.35 * len(cats) * len(names)), 3.5))
    w = 0.8 / len(names)
    for i, n in enumerate(names):
        ax.bar(x + i * w, [res["backbones"][n]["per_category_success_pct"][c] for c in cats], w, label=n)
    ax.set_xticks(x + 0.4 - w / 2, cats, rotation=70, fontsize=7)
    ax.set_ylabel("simulated success %"); ax.set_ylim(0, 100); ax.legend(); ax.grid(axis="y", alpha=0.3)
    fig.tight_layout(); fig.savefig(path, dpi=120); plt.close(fig)



# --------------------------------------------------------------------------- mesh modes


class MeshItem(NamedTuple):
    """One object of a mesh run.  key: its name in the tables (the file name, or
    ``"real/<name>"``); mesh: trimesh.Trimesh in metres, centred on its bounding box (object
    frame); sha256: of the source file; make(): the simulated CompoundObject (CoACD hulls,
    cached); info: file, scale (file units -> metres), extents_m (axis-aligned bounding box),
    longest_m, thinnest_m (the smallest side of the axis-aligned or oriented bounding box, metres:
    the mesh is nowhere wider across that side; above the 8 cm opening only rims, handles and
    other thin parts can be held)."""

    key: str
    mesh: object
    sha256: str
    make: Callable[[], object]
    info: dict


def _length(m: float) -> str:
    """A length in metres as text in a readable unit."""
    m = float(m)
    if m < 0.01:
        return f"{m * 1000:.2f} mm"
    return f"{m * 100:.1f} cm" if m < 1.0 else f"{m:.2f} m"


def mesh_files(folder) -> list[str]:
    """The mesh files of ``folder`` (suffixes ``MESH_SUFFIXES``, any case), sorted by name;
    ValueError when the folder is missing or holds none."""
    folder = os.fspath(folder)
    if not os.path.isdir(folder):
        raise ValueError(f"--meshes {folder}: no such folder")
    names = sorted(os.listdir(folder))
    found = [os.path.join(folder, n) for n in names
             if os.path.splitext(n)[1].lower() in MESH_SUFFIXES and os.path.isfile(os.path.join(folder, n))]
    if not found:
        other = [n for n in names if not n.startswith(".")]
        held = (f"it holds {len(other)} other entries (e.g. {', '.join(other[:3])})" if other else "it is empty")
        raise ValueError(f"--meshes {folder}: no mesh files ({', '.join(MESH_SUFFIXES)}); {held}")
    return found


def size_problem(mesh) -> str | None:
    """Why a mesh (metres) does not suit the Franka hand, or None: its longest bounding-box side
    outside ``MIN_SIZE_M``..``MAX_SIZE_M``."""
    longest = float(np.max(mesh.extents))
    if longest < MIN_SIZE_M:
        return (f"{_length(longest)} long after scaling: too small for the Franka hand (the longest side must be "
                f">= {_length(MIN_SIZE_M)}); check the file's units (--units, --scale)")
    if longest > MAX_SIZE_M:
        return (f"{_length(longest)} long after scaling: too big for the Franka hand, which opens "
                f"{_length(gripper.MAX_OPENING)} (the longest side must be <= {_length(MAX_SIZE_M)}); a file in "
                f"millimetres needs --units mm")
    return None


def _mesh_info(mesh, file: str, scale: float) -> dict:
    ext = np.asarray(mesh.extents, float)
    thin = float(ext.min())  # every side of a bounding box bounds the mesh's width across it from above
    try:
        thin = min(thin, float(np.min(mesh.bounding_box_oriented.extents)))
    except Exception:  # noqa: BLE001 - a degenerate hull has no oriented box: keep the axis-aligned one
        pass
    return {"file": file, "scale": float(scale), "extents_m": [float(x) for x in ext],
            "longest_m": float(ext.max()), "thinnest_m": thin}


def folder_items(folder, scale: float | None = None, units: str | None = None,
                 cache_dir: str | None = None) -> tuple[list[MeshItem], list[tuple[str, str]]]:
    """The usable meshes of ``folder`` and the (file name, reason) of those that are not:
    unreadable, without triangles, or sized outside ``MIN_SIZE_M``..``MAX_SIZE_M`` after
    scaling (``scale`` or ``units``, as :func:`hgd_jax.objects.mesh_io.load_mesh`)."""
    from hgd_jax import sim
    from hgd_jax.data.dataset import file_sha256
    import trimesh

    from hgd_jax.objects.mesh_io import load_mesh

    items, problems = [], []
    for path in mesh_files(folder):
        name = os.path.basename(path)
        try:
            mesh, T = load_mesh(path, scale=scale, units=units)
            # one vertex per position (STL stores each triangle's corners apart): the mesh's real
            # topology, so a closed mesh reads as watertight and its decomposition stays exact
            mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True, validate=False)
        except (ValueError, OSError) as e:
            problems.append((name, f"cannot use it: {e}"))
            continue
        why = size_problem(mesh)
        if why is not None:
            problems.append((name, why))
            continue
        make = functools.partial(sim.from_trimesh, mesh, name=name, category="mesh", cache_dir=cache_dir)
        items.append(MeshItem(name, mesh, file_sha256(path), make, _mesh_info(mesh, name, T[0, 0])))
    return items, problems


def real_val_items(cache_dir: str | None = None) -> list[MeshItem]:
    """The real-mesh validation set (the world's split "real_val", :mod:`hgd_jax.objects.real_meshes`):
    each mesh as the world builds it (its density, friction and hulls)."""
    from hgd_jax.objects import real_meshes, world

    cfg = world.default_config(cache_dir=cache_dir)
    rows = {r["name"]: r for r in real_meshes.manifest()}
    items = []
    for spec in world.object_specs("real_val", cfg):
        name = spec.object_id.split("/", 1)[1]
        mesh = real_meshes.load(name)
        make = functools.partial(world.make, spec, cfg)
        items.append(MeshItem(spec.object_id, mesh, rows[name]["sha256"], make,
                              _mesh_info(mesh, f"{name}.stl", rows[name]["scale"])))
    return items


def world_items(split: str, cache_dir: str | None = None, max_objects: int | None = None,
                stride: int = 1) -> list[MeshItem]:
    """Every ``stride``-th object (the first ``max_objects`` of those) of a split of the training
    world (:func:`hgd_jax.objects.world.object_specs`, ordered by family),
    each as the world builds it (:func:`hgd_jax.objects.world.make`); its mesh is the outer
    surface of the object's primitives (:func:`hgd_jax.objects.geometry.to_trimesh`), on which
    the cloud is sampled, as the trainer's clouds are.  sha256: of the object id and the world's
    version (objects are deterministic from them)."""
    import hashlib

    from hgd_jax.objects import world
    from hgd_jax.objects.geometry import to_trimesh

    if split not in world.WORLD_SPLITS or split == "real_val":
        raise ValueError(f"--world-split must be one of {[s for s in world.WORLD_SPLITS if s != 'real_val']} "
                         f"(the real meshes: --real-val), got {split!r}")
    cfg = world.default_config(cache_dir=cache_dir)

    items = []
    for spec in world.object_specs(split, cfg)[::stride][:max_objects]:
        make = functools.partial(world.make, spec, cfg)
        mesh = to_trimesh(make())
        sha = hashlib.sha256(f"{spec.object_id}@{world.WORLD_VERSION}".encode()).hexdigest()
        items.append(MeshItem(spec.object_id, mesh, sha, make, _mesh_info(mesh, spec.object_id, 1.0)))
    return items


def make_object_check(labeller: str, cfg):
    """(check(obj, poses (G, 4, 4)) -> outcome codes (G,), labeller name): MJX with every object
    padded to one layout and every call of one batch shape (one compile for all meshes), or the
    plain-MuJoCo reference."""
    from hgd_jax import sim
    use_mjx = labeller == "mjx" or (labeller == "auto" and jax.devices()[0].platform != "cpu")
    if not use_mjx:
        return lambda obj, poses: np.asarray(sim.reference_check(obj, poses, cfg).outcome), "mujoco"
    from hgd_jax.data.label_shards import padding_objects
    pads = padding_objects((0, 0, 0, 16))  # from_trimesh keeps <= 16 hulls

    def check(obj, poses):
        # no collision prescreen: every object's grasps then run as one chunk of one shape, so the
        # protocol compiles once for the whole run (the prescreen would pad each object's free
        # grasps to its own power of two, one compile per size); the outcomes are the same
        checker = sim.make_checker([obj, *pads], cfg)
        return np.asarray(checker.check(np.zeros(len(poses), np.int64), poses, prescreen=False).outcome)
    return check, "mjx"


def keep_clearest(poses: jax.Array, cloud: jax.Array, keep: int) -> jax.Array:
    """The ``keep`` of poses (K, 4, 4) whose open hand is clearest of cloud (N, 3), clearest first
    (stable: ties keep sampling order): score ``clear_weight * penetration + empty_weight * empty``
    (:func:`hgd_jax.selection.clearance_score`, weights of :func:`hgd_jax.selection.default_knobs`)."""
    from hgd_jax import selection
    order = jnp.argsort(selection.clearance_score(poses, cloud), stable=True)
    return poses[order[:keep]]  # (keep, 4, 4)


def _stream(key: str) -> int:
    """The per-object random stream: results do not depend on the folder's order or size."""
    return zlib.crc32(key.encode())


def object_cloud(item: MeshItem, points: int, seed: int) -> np.ndarray:
    """(points, 3) float32 cloud on ``item.mesh``'s surface, object frame, metres."""
    from hgd_jax.objects import sample_mesh_surface
    return sample_mesh_surface(item.mesh, points, seed=[seed, _stream(item.key)]).points


class NoStart(ValueError):
    """An object gives the chains no start (``--init antipodal``: no antipodal pair fits the opening)."""


def antipodal_starts(obj, num: int, seed: int, key: str) -> np.ndarray:
    """(num, 4, 4) antipodal candidates of the simulated object (the label shards' settings,
    :func:`hgd_jax.objects.sample_antipodal`), cycled when it has fewer; :class:`NoStart` when none."""
    from hgd_jax.data.label_shards import default_config
    from hgd_jax.objects.antipodal import sample_antipodal
    cands = sample_antipodal(obj, num, seed=np.random.default_rng([seed, _stream(key)]),
                             config=default_config().antipodal)
    if len(cands) == 0:
        raise NoStart("no antipodal candidate within the gripper's opening")
    return np.asarray(cands.poses)[np.arange(num) % len(cands)]


def evaluate_object(item: MeshItem, sample_fn, params, check, points: int, seed: int, starts=None) -> dict:
    """One object's record: decomposed, grasps sampled on its cloud, checked; outcome counts and
    percentages, the poses (G, 4, 4) and their outcome codes, seconds per stage.
    ``sample_fn(params, cloud, key, init)``; ``starts``: ``fn(obj, key) -> (G, 4, 4)``, the chains'
    ``init`` (None: the identity, which a prior-initialised sampler ignores); ``sample_fn`` None:
    the starts themselves are checked."""
    from hgd_jax import sim
    cloud = object_cloud(item, points, seed)
    key = jax.random.fold_in(jax.random.PRNGKey(seed), _stream(item.key))
    t = time.perf_counter()
    obj = item.make()
    t_decomp = time.perf_counter() - t
    t = time.perf_counter()
    init = np.eye(4) if starts is None else starts(obj, item.key)
    poses = init if sample_fn is None else sample_fn(params, jnp.asarray(cloud), key, jnp.asarray(init, jnp.float32))
    poses = np.asarray(jax.block_until_ready(poses), np.float64)
    t_sample = time.perf_counter() - t
    t = time.perf_counter()
    outcome = np.asarray(check(obj, poses), np.int64)
    t_check = time.perf_counter() - t
    counts = np.bincount(outcome, minlength=len(sim.OUTCOME_NAMES))
    pct = {n: float(100.0 * counts[k] / len(outcome)) for k, n in enumerate(sim.OUTCOME_NAMES)}
    return dict(item.info, object=item.key, sha256=item.sha256, hulls=len(obj.primitives), grasps=len(outcome),
                success_pct=pct["success"], outcome_pct=pct,
                outcome_counts={n: int(counts[k]) for k, n in enumerate(sim.OUTCOME_NAMES)},
                sample_s=t_sample, decompose_s=t_decomp, check_s=t_check,
                poses=np.round(poses, 7).tolist(), outcomes=outcome.tolist())


def _shown(path: str) -> str:
    """``path`` relative to the working directory when it lies under it (the repository's files)."""
    rel = os.path.relpath(os.path.abspath(path))
    return path if rel.startswith("..") else rel


def _record_path(work: str, item: MeshItem) -> str:
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", item.key)
    return os.path.join(work, f"{safe}-{item.sha256[:12]}.json")


def _finished(path: str, item: MeshItem) -> dict | None:
    """The saved record of ``item`` at ``path`` (None when missing, damaged or of another mesh)."""
    from hgd_jax import files
    if not os.path.isfile(path):
        return None
    try:
        rec = files.read_json(path, "eval_sampler object record")
    except files.FileFormatError:
        return None
    ok = isinstance(rec, dict) and rec.get("object") == item.key and rec.get("sha256") == item.sha256
    return rec if ok else None


OUTSIDE_M = 0.015  # a grasp centre this far outside the object closes its pads around empty space


def centre_distance(poses: np.ndarray, obj) -> np.ndarray:
    """(G,) m: the signed distance of each grasp centre (the point between the pads,
    ``gripper.GRASP_CENTER`` in the gripper frame) to the simulated object ``obj`` (a
    CompoundObject; :class:`hgd_jax.objects.geometry.ObjectSDF`, negative inside; outside a convex
    hull the largest of its face-plane distances, a lower bound); poses (G, 4, 4), object frame."""
    from hgd_jax import gripper
    from hgd_jax.objects.geometry import ObjectSDF
    poses = np.asarray(poses, np.float64)
    centre = poses[:, :3, :3] @ np.asarray(gripper.GRASP_CENTER, np.float64) + poses[:, :3, 3]  # (G, 3)
    return ObjectSDF(obj)(centre)


def summarise(rows: list[dict]) -> dict:
    """Pooled outcome rates over every grasp and the spread of per-object success."""
    from hgd_jax import sim
    counts = {n: sum(r["outcome_counts"][n] for r in rows) for n in sim.OUTCOME_NAMES}
    total = sum(counts.values())
    per = np.array([r["success_pct"] for r in rows], float)
    outside = sum(r.get("outside_pct", 0.0) * r["grasps"] for r in rows) / max(total, 1)
    return {"objects": len(rows), "grasps": total, "outside_pct": outside,
            "success_pct": 100.0 * counts["success"] / max(total, 1),
            "outcome_pct": {n: 100.0 * c / max(total, 1) for n, c in counts.items()},
            "mean_object_success_pct": float(per.mean()) if len(per) else float("nan"),
            "median_object_success_pct": float(np.median(per)) if len(per) else float("nan"),
            "objects_at_zero": int((per == 0).sum()),
            "objects_at_zero_pct": float(100.0 * (per == 0).mean()) if len(per) else float("nan")}


def summary_line(res: dict) -> str:
    s, o = res["summary"], res["summary"]["outcome_pct"]
    return (f"{s['objects']} objects x {res['grasps_per_object']} grasps ({res['labeller']}): success "
            f"{s['success_pct']:.1f} % (collision {o['collision']:.1f}, no contact {o['no_contact']:.1f}, "
            f"slipped {o['slipped']:.1f}, unstable {o['unstable']:.1f} %); per object median "
            f"{s['median_object_success_pct']:.0f} %, {s['objects_at_zero']} at 0 % "
            f"({s['objects_at_zero_pct']:.0f} %); grasp centre > {OUTSIDE_M * 100:.1f} cm outside the object "
            f"{s.get('outside_pct', float('nan')):.1f} %; {len(res['skipped'])} skipped")


def run_meshes(args) -> int:
    """The mesh modes (``--meshes DIR`` / ``--real-val``): see the module docstring."""
    from hgd_jax import sim
    from hgd_jax.data.dataset import config_hash, file_sha256
    from hgd_jax.train import pretrained

    params_path = args.params or pretrained.pretrained_path("dit-small" if args.small else "dit")
    if not os.path.isfile(params_path):
        raise SystemExit(f"error: no parameter file at {params_path}: pass --params PATH")
    params, model_cfg, meta = checkpoint.load_params(params_path)
    points = args.points or int(meta.get("sizes", {}).get("points", 1024))
    # the paper's schedule (the small model runs it fast on a CPU); --init antipodal: from --t-max
    sc = sampler_lib.SamplerConfig(t_max=args.t_max) if 0 < args.t_max < 1 else sampler_lib.SamplerConfig()
    try:
        if args.real_val:
            items, problems, source = real_val_items(args.cache_dir), [], "real_val"
        elif args.world_split is not None:
            items, problems = world_items(args.world_split, args.cache_dir, args.max_objects, args.world_stride), []
            source = f"world:{args.world_split}"
        else:
            items, problems = folder_items(args.meshes, args.scale, args.units, args.cache_dir)
            source = os.path.abspath(args.meshes)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    for name, why in problems:
        print(f"{'error' if args.strict else 'warning: skipping'} {name}: {why}", file=sys.stderr)
    if problems and args.strict:
        print(f"--strict: {len(problems)} unusable mesh file(s); nothing evaluated", file=sys.stderr)
        return 2
    if args.max_objects is not None:
        items = items[:args.max_objects]
    if not items:
        raise SystemExit(f"error: no usable mesh in {source} ({len(problems)} skipped)")

    sim_cfg = sim.default_config(**cpu_deadlock.with_safe_chunk(args.sim_set))
    check, labeller = make_object_check(args.labeller, sim_cfg)
    mode = "real_val" if args.real_val else ("world" if args.world_split is not None else "meshes")
    settings = {"format": 1, "params_sha256": file_sha256(params_path), "grasps": args.grasps, "points": points,
                "seed": args.seed, "schedule": [sc.num_levels, sc.steps_per_level, sc.refine_steps],
                "labeller": labeller, "sim_config": sim_config_record(sim_cfg), "scale": args.scale,
                "units": args.units, "cache_dir": args.cache_dir, "mode": mode}
    if args.collision_gamma:  # absent at 0, so the paper sampler's finished objects keep their folder
        settings["collision_gamma"] = args.collision_gamma
    if args.init != "prior":  # likewise
        settings.update(init=args.init, t_max=args.t_max)
    if args.candidates is not None:  # likewise
        settings["candidates"] = args.candidates
    if args.world_split is not None:
        settings.update(world_split=args.world_split, world_stride=args.world_stride)
    work = os.path.join(args.work_dir, config_hash(settings)[:16])
    rows, todo = {}, []
    for item in items:
        rec = _finished(_record_path(work, item), item)
        if rec is None:
            todo.append(item)
        else:
            rows[item.key] = rec
    device = jax.devices()[0].device_kind
    print(f"{len(items)} objects x {args.grasps} grasps, {points} points; labeller {labeller}; device {device}; "
          f"{len(rows)} finished earlier in {work}", file=sys.stderr)

    antipodal = args.init == "antipodal"
    starts = (lambda obj, key: antipodal_starts(obj, args.grasps, args.seed, key)) if antipodal else None
    fn, kn, gk, tgt = unguided_sampler(model_cfg, sc, args.candidates or args.grasps, args.collision_gamma,
                                       init="pose" if antipodal else "prior")
    if args.candidates is None:
        sample_fn = jax.jit(lambda p, cloud, key, init: fn(p, cloud, key, kn, tgt, gk, init))
    else:
        sample_fn = jax.jit(lambda p, cloud, key, init: keep_clearest(fn(p, cloud, key, kn, tgt, gk, init), cloud,
                                                                       args.grasps))
    if antipodal and args.t_max == 0:
        sample_fn = None  # the candidates themselves
    bar = tqdm(todo, desc="eval meshes", unit="object", file=sys.stderr, disable=not todo)
    for item in bar:
        bar.set_postfix_str(item.key)
        try:
            rec = evaluate_object(item, sample_fn, params, check, points, args.seed, starts)
        except NoStart as e:
            problems.append((item.key, str(e)))
            print(f"warning: skipping {item.key}: {e}", file=sys.stderr)
            continue
        except ValueError as e:  # the mesh cannot be decomposed (no volume, bad faces)
            problems.append((item.key, f"cannot simulate it: {e}"))
            print(f"{'error' if args.strict else 'warning: skipping'} {item.key}: {problems[-1][1]}", file=sys.stderr)
            if args.strict:
                bar.close()
                return 2
            continue
        atomic_write_text(_record_path(work, item), json.dumps(rec))
        rows[item.key] = rec
    bar.close()
    ordered = [rows[i.key] for i in items if i.key in rows]
    if not ordered:
        raise SystemExit(f"error: no mesh of {source} could be evaluated ({len(problems)} skipped)")
    by_key = {i.key: i for i in items}
    for r in ordered:  # against the simulated object (its decomposition is cached)
        gap = centre_distance(np.asarray(r["poses"]), by_key[r["object"]].make())
        r["outside_pct"] = float(100.0 * np.mean(gap > OUTSIDE_M))
    res = {"mode": settings["mode"], "source": source, "date": datetime.date.today().isoformat(), "device": device,
           "labeller": labeller, "params": _shown(params_path), "params_meta": meta, "settings": settings,
           "grasps_per_object": args.grasps, "points": points, "schedule": settings["schedule"],
           "summary": summarise(ordered),
           "objects": [{k: v for k, v in r.items() if k not in ("poses", "outcomes")} for r in ordered],
           "skipped": [{"object": n, "reason": why} for n, why in problems]}
    atomic_write_text(args.out, json.dumps(res, indent=1))
    write_mesh_report(res, args.report or os.path.splitext(args.out)[0] + ".md")
    plot_best_and_worst(res, {i.key: i for i in items}, ordered, args.plot or os.path.splitext(args.out)[0] + ".png",
                        points, args.seed)
    print(summary_line(res), file=sys.stderr)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


def write_mesh_report(res: dict, path: str) -> None:
    """The per-object markdown table of a mesh run, with its summary line and skipped files."""
    src = {"real_val": "the real-mesh validation set",
           "world": f"the training world's split `{res['source'].split(':', 1)[-1]}`"}.get(
        res["mode"], f"mesh folder `{res['source']}`")
    st = res["settings"]
    units = "" if res["mode"] in ("real_val", "world") else (
        f", units {st['units']}" if st["units"] else (f", scale {st['scale']:g}" if st["scale"] else ", metres"))
    kept = f" (the clearest of {st['candidates']} sampled)" if st.get("candidates") else ""
    lines = [f"Unguided grasps on {src}{units}: {res['summary']['objects']} objects x {res['grasps_per_object']} "
             f"grasps{kept}, {res['points']}-point clouds on the mesh surface, DiT `{res['params']}` "
             f"(step {res['params_meta'].get('step', '?')}), schedule {' x '.join(map(str, res['schedule'][:2]))} + "
             f"{res['schedule'][2]}, labeller {res['labeller']}, {res['device']}, {res['date']}.", "",
             f"**Summary**: {summary_line(res)}.", "",
             "| object | longest side cm | thinnest side cm | hulls | success % | collision % | no contact % | "
             f"slipped % | unstable % | centre > {OUTSIDE_M * 100:.1f} cm outside % |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["objects"]:
        o = r["outcome_pct"]
        lines.append(f"| {r['object']} | {r['longest_m'] * 100:.1f} | {r['thinnest_m'] * 100:.1f} | {r['hulls']} | "
                     f"{o['success']:.0f} | {o['collision']:.0f} | {o['no_contact']:.0f} | {o['slipped']:.0f} | "
                     f"{o['unstable']:.0f} | {r.get('outside_pct', float('nan')):.0f} |")
    if res["skipped"]:
        lines += ["", "Skipped:", ""] + [f"- {s['object']}: {s['reason']}" for s in res["skipped"]]
    atomic_write_text(path, "\n".join(lines) + "\n")


def plot_best_and_worst(res: dict, items: dict, rows: list[dict], path: str, points: int, seed: int,
                        per_side: int = 2) -> None:
    """PNG of the ``per_side`` best and worst objects: each cloud with its grasps, coloured by outcome
    (:func:`hgd_jax.viz.plot_scene`, one panel each, side by side)."""
    import tempfile

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    from hgd_jax import sim, viz
    from hgd_jax.atomic import atomic_write

    order = sorted(rows, key=lambda r: (-r["success_pct"], r["object"]))
    k = min(per_side, len(order) // 2) if len(order) > 1 else 1
    chosen = [("best", r) for r in order[:k]] + [("worst", r) for r in order[::-1][:k]]
    with tempfile.TemporaryDirectory() as tmp:
        panels = []
        for i, (which, r) in enumerate(chosen):
            colors = np.array([viz.OUTCOME_COLORS[int(o)] for o in r["outcomes"]])
            panel = os.path.join(tmp, f"{i}.png")
            viz.plot_scene(panel, object_cloud(items[r["object"]], points, seed), grasps=np.asarray(r["poses"]),
                           grasp_colors=colors, views=("iso",), dpi=100,
                           title=f"{which}: {r['object']}\n{r['success_pct']:.0f} % of {r['grasps']} held")
            panels.append(plt.imread(panel))
        nrow = 2 if len(panels) == 4 else 1  # best on the first row, worst on the second
        ncol = len(panels) // nrow
        fig, axes = plt.subplots(nrow, ncol, figsize=(5 * ncol, 5 * nrow + 0.6), squeeze=False)
        for ax, img in zip(axes.ravel(), panels):
            ax.imshow(img)
            ax.axis("off")
        fig.legend([Line2D([], [], color=viz.OUTCOME_COLORS[c], lw=2) for c in range(len(sim.OUTCOME_NAMES))],
                   list(sim.OUTCOME_NAMES), loc="lower center", ncol=len(sim.OUTCOME_NAMES))
        fig.suptitle(summary_line(res), fontsize=9, wrap=True)
        fig.tight_layout(rect=(0, 0.05, 1, 0.95))
        try:
            atomic_write(path, lambda f: fig.savefig(f, dpi=110, format="png"))
        finally:
            plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
