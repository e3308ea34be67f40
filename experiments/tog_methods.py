"""The methods of the task-oriented grasping benchmark: ids, labels, the paper's numbers, runners.

Method ids (``family_N``, N samples or chains):
  hgd_N                   HGDiffuser guided sampling, N chains (keep the lowest loss), prior init
  hgd_hand_N              the same from the hand-derived pose (the authors' code)
  hgdc_N, hgdp_N          HGDiffuser whose guidance adds a collision term (gamma * L_collision,
                          :func:`hgd_jax.diffusion.guidance.penetration`) or a pad-contact term
                          (pad_weight * L_pads, :func:`hgd_jax.diffusion.guidance.pads_off_contacts`);
                          not in the paper
  ts_N                    Ours-TS: unguided sampling of N, keep the lowest constraint loss
  mlp_N                   guided sampling with the MLP backbone (ablation)
  demograsp               rule-based conversion of the hand (no sampling)
  rta_sv, rta_mv          two-stage with a non-learned task-agnostic sampler: antipodal pairs
                          from a single-view cloud / 4 views merged, then the same filter
                          (:mod:`hgd_jax.baselines.antipodal`; stands in for the Contact-GraspNet
                          based RTAGrasp / RTAGrasp-MV)

:func:`build_methods` turns ids into ``fn(case, key) -> (pose (4, 4), extras dict)``, each
jitted once; :func:`run_method` runs one on every case with per-case wall-clock times.
"""
from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from hgd_jax import api
from hgd_jax.baselines.antipodal import antipodal_two_stage
from hgd_jax.baselines.demograsp import demograsp
from hgd_jax.diffusion import guidance
from hgd_jax.hand.targets import demo_to_target

ALL_METHODS = ("hgd_1", "hgd_100", "hgd_hand_1", "hgd_hand_100", "hgdc_1", "hgdc_100",
               "ts_100", "ts_200", "ts_500", "ts_1000", "demograsp", "rta_sv", "rta_mv", "mlp_1")
SMALL_METHODS = ("hgd_1", "hgd_8", "hgd_hand_1", "hgdc_1", "ts_8", "ts_16", "demograsp", "rta_sv", "rta_mv", "mlp_1")
DEFAULT_COLLISION_GAMMA = 30.0  # 1/m, hgdc_*: picked on the val split (experiments/results/tune_collision.md)
DEFAULT_PAD_WEIGHT = 0.03  # hgdp_*: weight of L_pads, best on the val split (+1.6 points, noise: experiments/results/tune_pads.md)
RTA_CANDIDATES = 100  # antipodal candidates per demonstration of rta_sv / rta_mv
PAPER = {  # the paper's Table I/II (success %, time s; RTX 3090)
    "demograsp": (27.85, None), "rta_sv": (59.06, None), "rta_mv": (71.47, 1.019),
    "ts_100": (71.18, 0.671), "ts_200": (75.35, 1.352), "ts_500": (78.12, 3.428), "ts_1000": (77.68, 6.793),
    "hgd_1": (81.21, 0.191), "hgd_100": (81.38, 0.716), "mlp_1": (71.35, 0.163)}
LABELS = {"demograsp": "DemoGrasp", "rta_sv": "Two-stage antipodal, 1 view (RTAGrasp stand-in)",
          "rta_mv": "Two-stage antipodal, 4 views (RTAGrasp-MV stand-in)", "mlp_1": "HGDiffuser w/o DiT (MLP), 1"}
GUIDED_DIT_FAMILIES = ("hgd", "hgd_hand", "hgdc", "hgdp")  # guided sampling with the DiT checkpoint
SAMPLER_FAMILIES = GUIDED_DIT_FAMILIES + ("ts", "mlp")  # methods run by hgd_jax.api
SINGLE_METHODS = ("demograsp", "rta_sv", "rta_mv")  # methods without a sample count


def label(m: str) -> str:
    """The report's name of method id `m`."""
    if m in LABELS:
        return LABELS[m]
    kind, n = m.rsplit("_", 1)
    return {"hgd": f"HGDiffuser, {n} sample(s)", "hgd_hand": f"HGDiffuser hand init, {n} sample(s)",
            "hgdc": f"HGDiffuser + collision term, {n} sample(s)",
            "hgdp": f"HGDiffuser + pad-contact term, {n} sample(s)",
            "ts": f"Ours-TS, {n} samples + filter"}[kind]


def parse_method(m: str) -> tuple[str, int]:
    """-> (family, n): family in hgd, hgd_hand, hgdc, hgdp, ts, mlp, demograsp, rta_sv, rta_mv;
    ValueError for an unknown id."""
    if m in SINGLE_METHODS:
        return m, 1
    head, _, n = m.rpartition("_")
    if head not in SAMPLER_FAMILIES or not n.isdigit() or int(n) < 1:
        raise ValueError(f"unknown method {m!r}; e.g. {', '.join(ALL_METHODS)}")
    return head, int(n)


def build_methods(methods, params, cfg, params_mlp, cfg_mlp, sampler_cfg, hand_model, knobs,
                  collision_gamma: float = DEFAULT_COLLISION_GAMMA, pad_weight: float = DEFAULT_PAD_WEIGHT):
    """method id -> fn(case, key) -> (pose (4, 4) numpy, extra dict); all jitted once.

    The sampling methods also take ``kn``, a :class:`hgd_jax.api.Knobs` override (traced:
    no recompile); hgdc_* / hgdp_* get `collision_gamma` / `pad_weight` on top of `knobs`."""
    fns = {}
    family_knobs = {"hgdc": knobs._replace(guidance=knobs.guidance._replace(gamma=jnp.float32(collision_gamma))),
                    "hgdp": knobs._replace(guidance=knobs.guidance._replace(pad_weight=jnp.float32(pad_weight)))}
    for m in methods:
        fam, n = parse_method(m)
        if fam in SAMPLER_FAMILIES:
            p, c = (params_mlp, cfg_mlp) if fam == "mlp" else (params, cfg)
            sc = api.SampleConfig(model=c, sampler=sampler_cfg, init="hand" if fam == "hgd_hand" else "prior",
                                  guided=fam != "ts", select="best", collision=fam == "hgdc", pads=fam == "hgdp")
            f = jax.jit(api.make_sample_fn(sc, n, 1))

            def run(case, key, kn=None, f=f, p=p, base=family_knobs.get(fam, knobs)):
                r = f(p, jnp.asarray(case.cloud, jnp.float32), case.hand, key, base if kn is None else kn, hand_model)
                r = jax.device_get(r)  # one transfer, then numpy indexing (no per-field device ops)
                return np.asarray(r.grasps[0]), {"loss": float(r.loss[0]), "region_distance": float(r.region_distance[0]),
                                                 "angle": float(r.angle[0]), "penetration": float(r.penetration[0])}
            fns[m] = run
        elif fam == "demograsp":
            f = jax.jit(lambda cloud, mano: demograsp(cloud, mano, model=hand_model))

            def run(case, key, f=f):
                return np.asarray(f(jnp.asarray(case.cloud, jnp.float32), case.hand)), {}
            fns[m] = run
        else:
            nviews = 1 if fam == "rta_sv" else 4
            tgt_fn = jax.jit(lambda cloud, mano: demo_to_target(mano, cloud, knobs.contact, model=hand_model))

            def run(case, key, nviews=nviews, tgt_fn=tgt_fn):
                pts = np.concatenate([v.points for v in case.views[:nviews]])
                nrm = np.concatenate([v.normals for v in case.views[:nviews]])
                rng = np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel().tolist())
                t = tgt_fn(jnp.asarray(pts[:: nviews], jnp.float32), case.hand)
                r = antipodal_two_stage(pts, nrm, guidance.GraspTarget(t.point, t.rot), knobs.guidance, rng,
                                        RTA_CANDIDATES)
                if r.num_candidates == 0:  # nothing found: the hand-derived pose
                    return r.pose, {"candidates": 0}
                return r.pose, {"loss": r.loss, "candidates": r.num_candidates}
            fns[m] = run
    return fns


def run_method(fn, cases, key, **kw):
    """One method on every case: warm-up (compile, untimed) then one call per case.
    -> (poses (C, 4, 4), times (C,) s, extras, key after the splits)."""
    key, kw_key = jax.random.split(key)
    fn(cases[0], kw_key, **kw)  # warm-up (compile), untimed
    poses = np.zeros((len(cases), 4, 4))
    times = np.zeros(len(cases))
    extras = [None] * len(cases)
    for ci, case in enumerate(cases):
        key, k = jax.random.split(key)
        t1 = time.perf_counter()
        g, extra = fn(case, k, **kw)
        times[ci] = time.perf_counter() - t1
        poses[ci], extras[ci] = g, extra
    return poses, times, extras, key
