"""Markdown tables and PNG plots of a task-oriented grasping benchmark result (:mod:`experiments.benchmark_tog`).

:func:`report_markdown`: per method success / simulated success / compliance / the authors'
criterion / time, the paper's numbers beside them, Ours-TS vs HGDiffuser by sample count,
why grasps fail, success per category.  :func:`write_plots`: success vs time per object
(log scale) and success per category.
"""
from __future__ import annotations

import os

import numpy as np

from experiments.tog_methods import parse_method
from hgd_jax.atomic import atomic_write

FAILURE_LABELS = {"success": "success", "demo_region_off_part": "demo's P_region off its part",
                  "held_pads_off_part": "held, a pad off the part", "held_approach_off": "held, approach > 45 deg",
                  "not_held_compliant": "compliant, not held", "not_held_not_compliant": "neither"}


def _f(x, nd=1):
    return "-" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.{nd}f}"


def report_markdown(res: dict) -> str:
    """The markdown tables of a benchmark result (its ``meta``, ``paper`` and ``methods``)."""
    meth = res["methods"]
    meta = res["meta"]
    out = [f"### Task-oriented grasping ({meta['num_cases']} demonstrations, {len(meta['categories'])} categories, "
           f"{meta['backend']}: {meta.get('card', meta['device'])})", "",
           f"Checkpoint: `{meta['params']}`" + (f", MLP: `{meta['params_mlp']}`" if meta.get("params_mlp") else "")
           + f"; sim: {meta['sim']}; sampler {meta['sampler']['num_levels']} x {meta['sampler']['steps_per_level']}"
           f" + {meta['sampler']['refine_steps']}; demo set v{meta['demo_set'].get('version')} "
           f"`{str(meta['demo_set'].get('digest', ''))[:12]}`.", "",
           "| method | success % | sim % | compliant % | success, authors' criterion % | time / object (s) "
           "| paper success % | paper time (s) |",
           "|---|---|---|---|---|---|---|---|"]
    for m, r in meth.items():
        p = res["paper"].get(m, {})
        out.append(f"| {r['label']} | {_f(r['success'])} | {_f(r['sim'])} | {_f(r['compliant'])} | "
                   f"{_f(r.get('success_authors'))} | "
                   f"{_f(r['time_mean'], 3)} | {_f(p.get('success'), 2)} | {_f(p.get('time'), 3)} |")
    counts = sorted({parse_method(m)[1] for m in meth if parse_method(m)[0] in ("ts", "hgd")})
    if counts:
        out += ["", "| samples | Ours-TS success % | Ours-TS time (s) | HGDiffuser success % | HGDiffuser time (s) |",
                "|---|---|---|---|---|"]
        for n in counts:
            ts, hg = meth.get(f"ts_{n}"), meth.get(f"hgd_{n}")
            out.append(f"| {n} | {_f(ts and ts['success'])} | {_f(ts and ts['time_mean'], 3)} | "
                       f"{_f(hg and hg['success'])} | {_f(hg and hg['time_mean'], 3)} |")
    if all("failures" in r for r in meth.values()):
        keys = list(next(iter(meth.values()))["failures"])
        out += ["", "| why not a success (count of demos) | " + " | ".join(meth) + " |", "|---" * (len(meth) + 1) + "|"]
        out += [f"| {FAILURE_LABELS.get(k, k)} | " + " | ".join(str(meth[m]["failures"][k]) for m in meth) + " |"
                for k in keys]
    cats = meta["categories"]
    out += ["", "| category | " + " | ".join(meth) + " |", "|---" * (len(meth) + 1) + "|"]
    for c in cats:
        out.append(f"| {c} | " + " | ".join(_f(meth[m]["per_category"].get(c)) for m in meth) + " |")
    out += ["", "success = simulated success AND task-compliant (both pads on the demonstrated part, approach "
            "within 45 deg of the demonstrated wrist approach); authors' criterion = simulated success AND grasp "
            "centre within 5 cm of P_region AND approach within 45 deg (the authors' evaluation, no part labels, "
            "what the paper's numbers used); time per object, jitted, after warm-up."]
    return "\n".join(out) + "\n"


def write_plots(res: dict, outdir: str) -> list[str]:
    """tog_success_vs_time.png and tog_per_category.png in `outdir` (created); -> their paths."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    os.makedirs(outdir, exist_ok=True)
    meth = res["methods"]
    paths = []
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for m, r in meth.items():
        ax.scatter(max(r["time_mean"], 1e-4), r["success"], s=30)
        ax.annotate(m, (max(r["time_mean"], 1e-4), r["success"]), fontsize=7, xytext=(3, 3),
                    textcoords="offset points")
    ax.set_xscale("log")
    ax.set_xlabel("time per object [s]")
    ax.set_ylabel("task-oriented success [%]")
    ax.set_title(f"success vs time ({res['meta']['backend']})")
    ax.grid(alpha=0.3)
    paths.append(_save(fig, os.path.join(outdir, "tog_success_vs_time.png")))
    cats = res["meta"]["categories"]
    fig, ax = plt.subplots(figsize=(max(6, 0.5 * len(cats) * max(1, len(meth)) / 3), 4))
    w = 0.8 / max(1, len(meth))
    for k, (m, r) in enumerate(meth.items()):
        vals = [r["per_category"].get(c, np.nan) for c in cats]
        ax.bar(np.arange(len(cats)) + k * w, vals, w, label=m)
    ax.set_xticks(np.arange(len(cats)) + 0.4 - w / 2)
    ax.set_xticklabels(cats, rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("success [%]")
    ax.legend(fontsize=6, ncol=3)
    fig.tight_layout()
    paths.append(_save(fig, os.path.join(outdir, "tog_per_category.png")))
    return paths


def _save(fig, path):
    import matplotlib.pyplot as plt
    try:
        return atomic_write(path, lambda f: fig.savefig(f, dpi=110, format="png"))
    finally:
        plt.close(fig)
