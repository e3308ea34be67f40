"""Task-agnostic sampler ablation on the procedural test split (the paper's DiT vs MLP table).

    python -m experiments.eval_sampler --small                         # CPU smoke run
    python -m experiments.eval_sampler --params runs/dit/params.npz --params-mlp runs/mlp/params.npz \
        --objects-per-category 4 --grasps 32 --out experiments/results/eval_sampler.json

Unguided sampling of N grasps per test object (the paper's sampler: 70 levels x 2 steps +
50 refinement steps, prior initialisation), every grasp checked by the MJX protocol
(:mod:`hgd_jax.sim`).  Reports per backbone: simulated success rate, collision rate,
other outcome rates, diversity (mean pairwise distance of grasp centres [cm] and mean
pairwise symmetric rotation angle [deg] among the successful grasps of an object),
per-category success, sampling time; a bar plot per category and a markdown table.
The test split is never used for training or tuning.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments import cli
from hgd_jax.atomic import atomic_write_text
from hgd_jax.train import checkpoint
from hgd_jax.diffusion import guidance
from hgd_jax.nn import score_network as model_lib
from hgd_jax.diffusion import langevin as sampler_lib
from hgd_jax.diffusion import grasp_sampler as sampling
from hgd_jax.objects import make_object, object_split, sample_surface
from hgd_jax.sim import cpu_deadlock

PAPER = {"dit": 80.65, "mlp": 71.35}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    cli.add_params_arguments(p, "DiT parameter file (default: the shipped checkpoint)",
                             mlp_help="MLP parameter file (default: the shipped one, if any)")
    p.add_argument("--objects-per-category", type=int, default=4)
    p.add_argument("--categories", default="all")
    p.add_argument("--grasps", type=int, default=32, help="grasps sampled per object")
    p.add_argument("--points", type=int, default=1024)
    p.add_argument("--objects-per-call", type=int, default=32, help="objects vmapped in one sampling call")
    p.add_argument("--small", action="store_true", help="CPU smoke: 2 categories x 1 object, 4 grasps, short schedule")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--labeller", choices=["auto", "mjx", "mujoco"], default="auto",
                   help="auto: MJX on a GPU, plain MuJoCo on the CPU (same protocol)")
    cli.add_sim_set_argument(p)
    p.add_argument("--out", default="experiments/results/eval_sampler.json")
    p.add_argument("--report", default=None, help="markdown table path (default: next to --out)")
    p.add_argument("--plot", default=None, help="bar plot PNG (default: next to --out)")
    return p.parse_args(argv)


def load_backbones(args):
    from hgd_jax.train import pretrained
    out = {}
    for name, path in (("dit", args.params), ("mlp", args.params_mlp)):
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
    results = {"device": jax.devices()[0].device_kind, "labeller": labeller, "sim_config": dataclasses.asdict(sim_cfg),
               "grasps_per_object": args.grasps,
               "objects": [f"{c}_{s}" for c, s in inst], "schedule": [sc.num_levels, sc.steps_per_level, sc.refine_steps],
               "backbones": {}}
    for name, (params, cfg) in load_backbones(args).items():
        fn = sampling.make_grasp_sampler(cfg, sc, args.grasps, guided=False)
        batched = jax.jit(jax.vmap(fn, in_axes=(None, 0, 0, None, None, None, None)))
        kn, gk, tgt = sampler_lib.default_knobs(), guidance.default_knobs(), sampling.identity_target()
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
            "diversity_centre_cm": float(np.nanmean(div[:, 0])), "diversity_angle_deg": float(np.nanmean(div[:, 1])),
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


def write_report(res: dict, path: str) -> None:
    lines = [f"Test split: {len(res['objects'])} objects x {res['grasps_per_object']} unguided grasps, "
             f"labeller {res['labeller']}, {res['device']}.", "",
             "| backbone | simulated success % | collision % | no contact % | slipped % | diversity (cm / deg) | ms per object | paper success % |",
             "|---|---|---|---|---|---|---|---|"]
    for n, b in res["backbones"].items():
        o = b["outcome_pct"]
        lines.append(f"| {n} | {b['success_pct']:.1f} | {o['collision']:.1f} | {o['no_contact']:.1f} | {o['slipped']:.1f} | "
                     f"{b['diversity_centre_cm']:.1f} / {b['diversity_angle_deg']:.0f} | {b['sampling_s_per_object']*1e3:.1f} | "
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


if __name__ == "__main__":
    raise SystemExit(main())
