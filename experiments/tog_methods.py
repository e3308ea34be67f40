"""The methods of the task-oriented grasping benchmark: ids, labels, the paper's numbers, runners.

Method ids (``family_N``, N samples or chains):
  hgd_N                   HGDiffuser guided sampling, N chains (keep the lowest loss), prior init
  hgd_hand_N              the same from the hand-derived pose (the authors' code)
  hgdc_N, hgdp_N          HGDiffuser whose guidance adds a collision term (gamma * L_collision,
                          :func:`hgd_jax.diffusion.guidance.penetration`) or a pad-contact term
                          (pad_weight * L_pads, :func:`hgd_jax.diffusion.guidance.pads_off_contacts`);
                          not in the paper
  hgdt_N                  N guided chains ranked by the guidance loss + the pads' distance to the
                          demonstrated contacts (:mod:`hgd_jax.selection`); not in the paper
  hgdg_N                  hgdt_N's ranking plus the open hand's clearance: its penetration of the
                          cloud and a pad that closes on nothing (``SelectConfig.clearance``);
                          not in the paper
  hgdd_N                  the same ranking plus the grasp discriminator's -log p(hold)
                          (:mod:`hgd_jax.nn.discriminator`); not in the paper
  hgdv_N                  hgdd_N, then the best ``verify_top`` candidates checked by the MJX check
                          inside the same jitted call, the best verified one kept; not in the paper
  ts_N                    Ours-TS: unguided sampling of N, keep the lowest constraint loss
  mlp_N                   guided sampling with the MLP backbone (ablation)
  demograsp               rule-based conversion of the hand (no sampling)
  rta_sv, rta_mv          two-stage with a non-learned task-agnostic sampler: antipodal pairs
                          from a single-view cloud / 4 views merged, then the same filter
                          (:mod:`hgd_jax.baselines.antipodal`; stands in for the Contact-GraspNet
                          based RTAGrasp / RTAGrasp-MV)

:func:`build_methods` turns ids into ``fn(case, key) -> (pose (4, 4), extras dict)``, each
jitted once; :func:`run_method` runs one on every case with per-case wall-clock times.
Keys: :func:`method_key` folds the crc32 of the method id into the run's key; :func:`run_method`
splits that key once per case in case order, so a method's grasps depend on its name, the
seed and the cases, not on the other methods of the run or their order.
"""
from __future__ import annotations

import time
import zlib

import jax
import jax.numpy as jnp
import numpy as np

from hgd_jax import api, selection
from hgd_jax.baselines.antipodal import antipodal_two_stage
from hgd_jax.baselines.demograsp import demograsp
from hgd_jax.diffusion import guidance
from hgd_jax.hand import mano as mano_lib
from hgd_jax.hand.targets import demo_to_target

ALL_METHODS = ("hgd_1", "hgd_100", "hgd_hand_1", "hgd_hand_100", "hgdc_1", "hgdc_100",
               "ts_100", "ts_200", "ts_500", "ts_1000", "demograsp", "rta_sv", "rta_mv", "mlp_1",
               "hgdt_100", "hgdd_8", "hgdd_32", "hgdd_100", "hgdv_8", "hgdv_32", "hgdv_100")
SMALL_METHODS = ("hgd_1", "hgd_8", "hgd_hand_1", "hgdc_1", "ts_8", "ts_16", "demograsp", "rta_sv", "rta_mv", "mlp_1")
DEFAULT_COLLISION_GAMMA = 30.0  # 1/m, hgdc_*: picked on the val split (experiments/results/tune_collision.md)
DEFAULT_PAD_WEIGHT = 0.03  # hgdp_*: weight of L_pads, best on the val split (+1.6 points, noise: experiments/results/tune_pads.md)
DEFAULT_VERIFY_TOP = 8  # hgdv_*: candidates checked by MJX per demonstration
RTA_CANDIDATES = 100  # antipodal candidates per demonstration of rta_sv / rta_mv
PAPER = {  # the paper's Table I/II (success %, time s; RTX 3090)
    "demograsp": (27.85, None), "rta_sv": (59.06, None), "rta_mv": (71.47, 1.019),
    "ts_100": (71.18, 0.671), "ts_200": (75.35, 1.352), "ts_500": (78.12, 3.428), "ts_1000": (77.68, 6.793),
    "hgd_1": (81.21, 0.191), "hgd_100": (81.38, 0.716), "mlp_1": (71.35, 0.163)}
LABELS = {"demograsp": "DemoGrasp", "rta_sv": "Two-stage antipodal, 1 view (RTAGrasp stand-in)",
          "rta_mv": "Two-stage antipodal, 4 views (RTAGrasp-MV stand-in)", "mlp_1": "HGDiffuser w/o DiT (MLP), 1"}
GUIDED_DIT_FAMILIES = ("hgd", "hgd_hand", "hgdc", "hgdp")  # guided sampling with the DiT checkpoint
SAMPLER_FAMILIES = GUIDED_DIT_FAMILIES + ("ts", "mlp")  # methods run by hgd_jax.api
SELECT_FAMILIES = ("hgdt", "hgdg", "hgdd", "hgdv")  # guided candidates ranked by hgd_jax.selection
DISCRIMINATOR_FAMILIES = ("hgdd", "hgdv")
SINGLE_METHODS = ("demograsp", "rta_sv", "rta_mv")  # methods without a sample count


def label(m: str) -> str:
    """The report's name of method id `m`."""
    if m in LABELS:
        return LABELS[m]
    kind, n = m.rsplit("_", 1)
    return {"hgd": f"HGDiffuser, {n} sample(s)", "hgd_hand": f"HGDiffuser hand init, {n} sample(s)",
            "hgdc": f"HGDiffuser + collision term, {n} sample(s)",
            "hgdp": f"HGDiffuser + pad-contact term, {n} sample(s)",
            "hgdt": f"HGDiffuser, {n} ranked by loss + pad contacts",
            "hgdg": f"HGDiffuser, {n} ranked by loss + pad contacts + clearance",
            "hgdd": f"HGDiffuser, {n} ranked by discriminator + loss + pad contacts",
            "hgdv": f"HGDiffuser, {n} ranked, best MJX-verified",
            "ts": f"Ours-TS, {n} samples + filter"}[kind]


def parse_method(m: str) -> tuple[str, int]:
    """-> (family, n): family in hgd, hgd_hand, hgdc, hgdp, hgdt, hgdg, hgdd, hgdv, ts, mlp, demograsp,
    rta_sv, rta_mv; ValueError for an unknown id."""
    if m in SINGLE_METHODS:
        return m, 1
    head, _, n = m.rpartition("_")
    if head not in SAMPLER_FAMILIES + SELECT_FAMILIES or not n.isdigit() or int(n) < 1:
        raise ValueError(f"unknown method {m!r}; e.g. {', '.join(ALL_METHODS)}")
    return head, int(n)


def method_key(key: jax.Array, method: str) -> jax.Array:
    """The key of method id `method` in a run keyed by `key`: ``fold_in(key, crc32(method))``."""
    return jax.random.fold_in(key, np.uint32(zlib.crc32(method.encode())))


def build_methods(methods, params, cfg, params_mlp, cfg_mlp, sampler_cfg, hand_model, knobs,
                  collision_gamma: float = DEFAULT_COLLISION_GAMMA, pad_weight: float = DEFAULT_PAD_WEIGHT,
                  disc_params=None, disc_cfg=None, select_knobs=None, verify_top: int = DEFAULT_VERIFY_TOP,
                  check=None, object_index=None):
    """method id -> fn(case, key) -> (pose (4, 4) numpy, extra dict); all jitted once.

    The sampling methods also take ``kn``, a :class:`hgd_jax.api.Knobs` override (traced:
    no recompile); hgdc_* / hgdp_* get `collision_gamma` / `pad_weight` on top of `knobs`.
    hgdt_* / hgdd_* / hgdv_* rank with :mod:`hgd_jax.selection` (`select_knobs`, default
    :func:`hgd_jax.selection.default_knobs`); hgdd_* / hgdv_* need the discriminator
    (`disc_params`, `disc_cfg`); hgdv_* checks ``min(verify_top, N)`` candidates with
    ``check(obj_index, poses)`` (:func:`hgd_jax.sim.make_check_fn`), ``object_index(case)``
    giving the case's object index in it."""
    fns = {}
    select_knobs = selection.default_knobs() if select_knobs is None else select_knobs
    family_knobs = {"hgdc": knobs._replace(guidance=knobs.guidance._replace(gamma=jnp.float32(collision_gamma))),
                    "hgdp": knobs._replace(guidance=knobs.guidance._replace(pad_weight=jnp.float32(pad_weight)))}
    for m in methods:
        fam, n = parse_method(m)
        if fam in SELECT_FAMILIES:
            fns[m] = _select_method(fam, n, params, cfg, sampler_cfg, hand_model, knobs, disc_params, disc_cfg,
                                    select_knobs, verify_top, check, object_index)
        elif fam in SAMPLER_FAMILIES:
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


def _select_method(fam, n, params, cfg, sampler_cfg, hand_model, knobs, disc_params, disc_cfg, select_knobs,
                   verify_top, check, object_index):
    """fn(case, key, kn=None) of an hgdt / hgdg / hgdd / hgdv method: N guided chains (prior init), the
    demonstration's contact mask, then :func:`hgd_jax.selection.make_selector` -- one jitted call."""
    use_disc = fam in DISCRIMINATOR_FAMILIES
    if use_disc and (disc_params is None or disc_cfg is None):
        raise ValueError(f"{fam}_{n} needs the discriminator's params and config")
    m = min(int(verify_top), n) if fam == "hgdv" else 0
    if m and (check is None or object_index is None):
        raise ValueError(f"{fam}_{n} needs an MJX check over the cases' objects")
    sc = api.SampleConfig(model=cfg, sampler=sampler_cfg, init="prior", guided=True, select="none")
    sample = api.make_sample_fn(sc, n, None)
    sel_cfg = selection.SelectConfig(discriminator=use_disc, pads=True, clearance=fam == "hgdg", verify_top=m,
                                     num_keep=1,
                                     disc=disc_cfg if use_disc else selection.SelectConfig().disc)
    select = selection.make_selector(sel_cfg, check if m else None)

    def full(p, dp, cloud, hand, key, kn, sk, obj_index, model):
        r = sample(p, cloud, hand, key, kn, model)
        demo = demo_to_target(mano_lib.forward(model, hand), cloud, kn.contact)
        s = select(dp, cloud, demo.contact_mask, r.grasps, r.loss, r.target.rot, sk, obj_index)
        i = s.index[0]
        return (s.grasps[0], r.loss[i], r.region_distance[i], r.angle[i], r.penetration[i], s.probability[0],
                s.pad_distance[0], s.outcome[0], s.tier[0], i)
    f = jax.jit(full)

    def run(case, key, kn=None, sk=None):
        oi = object_index(case) if m else 0
        out = jax.device_get(f(params, disc_params if use_disc else None, jnp.asarray(case.cloud, jnp.float32),
                               case.hand, key, knobs if kn is None else kn, select_knobs if sk is None else sk,
                               jnp.int32(oi), hand_model))
        pose, loss, dist, angle, pen, prob, pad_d, outcome, tier, idx = out
        extra = {"loss": float(loss), "region_distance": float(dist), "angle": float(angle),
                 "penetration": float(pen), "pad_distance": float(pad_d), "candidate": int(idx)}
        if use_disc:
            extra["probability"] = float(prob)
        if m:
            extra.update(verified_outcome=int(outcome), tier=int(tier))
        return np.asarray(pose), extra
    return run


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
