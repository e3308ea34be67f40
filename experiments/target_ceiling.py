"""How often the demonstration's own target puts both pads on the demonstrated part.

    python -m experiments.target_ceiling --demos data_cache/demos_val_1

No learned model and no simulation: for every demonstration the gripper is placed exactly at
the target the guidance asks for -- orientation D_direct, grasp centre (0.1034 m along the
approach axis) on P_region, object frame, metres -- and the benchmark's pad test
(:func:`hgd_jax.metrics.task_compliance`, part labels) says whether both pads close on the
demonstrated part.  A sampler that tracks its target exactly scores this share at best; the
rows below vary the target to see what a different one would give:

* the grasp centre: P_region (the mean hand contact), the centroid of the cloud within
  2 / 3 cm of it, the mean contact of the finger segments only (not the palm), the medoid
  of the contacts, and P_region 1 / 2 cm deeper or shallower along the approach axis;
* the closing axis (the roll about D_direct's approach axis, 0..165 deg in 15 deg steps):
  the roll closest to the local thin direction (PCA of the cloud within 3 cm of P_region, in
  the plane across the approach), the best roll by the labels (an upper bound, not a
  method), and label-free picks over the rolls that use only the cloud, P_region and the
  hand's contacts -- the narrowest gap between the points the pads first meet, those points
  nearest P_region, nearest the contacts (:func:`hgd_jax.selection.pad_contact_distance`),
  the lowest L_pad_region (:func:`hgd_jax.diffusion.guidance.pads_off_region`) -- each plus
  ``--roll-penalty`` metres per radian away from D_direct's roll (ties go to D_direct);
* a part cue without labels (:func:`hgd_jax.objects.cloud_segments.segment_cloud`, the cloud cut
  into smooth convex segments at its concave creases): the roll whose two pads' first points
  both lie in the segment holding P_region (or holding most of the hand's contacts), the
  nearest P_region among those (the same roll penalty; the nearest P_region of all rolls when
  none qualifies); the centre moved to the centroid of that segment within 3 cm of P_region,
  alone and with that roll; and the same roll rule with the cloud's part labels in place of the
  segments (the rule's upper bound, not a method).

Prints a markdown table (share of the demonstrations, %); ``--report`` also writes it.
``--sweep FILE`` (a :mod:`experiments.tune_guidance` result on the same demo set) adds, for its
first setting, how the grasps that hold but are not task-compliant split by their target: it
passes the pad test at D_direct's roll, only at another roll, or at none.
"""
from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from experiments import cli
from hgd_jax import gripper, metrics, selection
from hgd_jax.atomic import atomic_write_text
from hgd_jax.demos import cases as cases_lib
from hgd_jax.diffusion import guidance
from hgd_jax.hand import mano as mano_lib
from hgd_jax.hand.builtin import builtin_hand
from hgd_jax.hand.contacts import contacts
from hgd_jax.objects import cloud_segments
from hgd_jax.objects.geometry import ObjectSDF

ROLLS = np.deg2rad(np.arange(0.0, 180.0, 15.0))  # rad, about D_direct's approach axis
FINGER_SEGMENTS_FROM = 1  # contacts' hand part: 0 is the palm (MANO joint 0), 1..15 finger segments


def hand_pose(rot: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(4, 4) gripper pose with orientation rot (3, 3) and grasp centre `centre` (3,) m."""
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = centre - rot[:, 2] * gripper.GRASP_CENTER[2]
    return pose


def rolled(rot: np.ndarray, roll: float) -> np.ndarray:
    """rot @ Rz(roll): the same approach axis, the closing axis turned by roll [rad]."""
    c, s = np.cos(roll), np.sin(roll)
    return rot @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def thin_roll(cloud: np.ndarray, point: np.ndarray, rot: np.ndarray, radius: float = 0.03) -> float:
    """The roll [rad] in ROLLS whose closing axis is nearest the direction, across the approach
    axis, in which the cloud within `radius` m of `point` is thinnest (local PCA)."""
    z = rot[:, 2]
    near = cloud[np.linalg.norm(cloud - point, axis=-1) < radius]
    if len(near) < 3:
        return 0.0
    q = near - near.mean(0)
    q = q - np.outer(q @ z, z)
    _, vec = np.linalg.eigh(q.T @ q)
    across = [vec[:, k] for k in range(3) if abs(vec[:, k] @ z) < 0.5]
    thin = across[0]
    xs = np.stack([rolled(rot, r)[:, 0] for r in ROLLS])
    return float(ROLLS[np.argmax(np.abs(xs @ thin))])


def in_segment_roll(first: np.ndarray, hit: np.ndarray, segments: np.ndarray, segment: int, to_point: np.ndarray,
                    penalty: np.ndarray) -> int:
    """Index into ROLLS of the roll whose pads' first points (cloud indices `first` (R, 2), `hit`
    (R, 2) bool) both lie in `segment` of `segments` (N,), lowest `to_point` (R,) m + `penalty`
    (R,) m among those (among all rolls when none qualifies); ties go to the lower index."""
    inside = hit.all(-1) & (segments[first] == segment).all(-1)
    return int(np.argmin(to_point + penalty + np.where(inside, 0.0, 1.0) + 1e-9 * np.arange(len(to_point))))


def split_failures(sweep: dict, roll_grid: np.ndarray, num_cases: int) -> str:
    """Held but non-compliant grasps of the sweep's first setting, split by their target's
    pad test at the rolls of `roll_grid` (C, R) bool (column 0: D_direct's roll)."""
    st = sweep["settings"][0]
    outcome, comp = np.asarray(st["case_outcome"]), np.asarray(st["case_compliant"], bool)
    if len(outcome) != num_cases:
        raise SystemExit(f"--sweep has {len(outcome)} cases, the demo set {num_cases}")
    held_off = (outcome == 0) & ~comp  # 0: SUCCESS (hgd_jax.sim.OUTCOME_NAMES)
    at_d, anywhere = roll_grid[:, 0], roll_grid.any(1)
    return (f"Setting `{st['name']}`: {int(held_off.sum())} grasps hold but are not compliant; their target "
            f"passes the pad test at D_direct's roll for {int((held_off & at_d).sum())}, only at another roll "
            f"for {int((held_off & ~at_d & anywhere).sum())}, at none for {int((held_off & ~anywhere).sum())}.")


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description="Pad compliance of the demonstrations' own targets (no model).")
    cli.add_demo_set_arguments(ap, "data_cache/demos_val_1", "demo-set dir")
    ap.add_argument("--split", default="val")
    cli.add_cloud_and_seed_arguments(ap)
    ap.add_argument("--roll-penalty", type=float, default=0.01, help="m per rad away from D_direct's roll")
    ap.add_argument("--seg-neighbours", type=int, default=cloud_segments.default_config().neighbours,
                    help="cloud segments: kNN graph degree")
    ap.add_argument("--seg-crease", type=float, default=cloud_segments.default_config().crease,
                    help="cloud segments: concavity threshold (dimensionless)")
    ap.add_argument("--seg-min-size", type=int, default=cloud_segments.default_config().min_size,
                    help="cloud segments: fewest points of a segment")
    ap.add_argument("--report", default=None, help="also write the markdown table here")
    ap.add_argument("--sweep", default=None, help="a tune_guidance JSON of the same demo set: split its first "
                                                  "setting's held, non-compliant grasps by their target")
    return ap


def main(argv=None) -> dict:
    args = parser().parse_args(argv)
    hand_model = builtin_hand()
    cases, _ = cases_lib.load_cases(args.demos, args.split, args.objects_per_category, args.demo_seed, None, None,
                                    hand_model, args.num_points, args.seed, args.max_demos, progress=False)
    touch = jax.jit(lambda hand, cloud: contacts(mano_lib.forward(hand_model, hand), cloud))
    pad_points = jax.jit(selection.pad_contact_points)
    pad_contact = jax.jit(selection.pad_contact_distance)
    region_term = jax.jit(jax.vmap(guidance.pads_off_region, (0, 0, None, None)))
    lam = args.roll_penalty * np.minimum(ROLLS, np.pi - ROLLS)  # m
    seg_cfg = cloud_segments.SegmentConfig(args.seg_neighbours, args.seg_crease, args.seg_min_size)
    rows = {}
    num_segments = []
    roll_grid = []  # (C, R) bool: the target at each roll passes the pad test

    def put(name, ok):
        rows.setdefault(name, []).append(bool(ok))

    for case in tqdm(cases, desc="targets"):
        sdf = ObjectSDF(case.obj)
        rot0, point = np.asarray(case.target.rot, float), np.asarray(case.target.point, float)
        cloud = np.asarray(case.cloud, float)
        c = touch(case.hand, jnp.asarray(cloud, jnp.float32))
        mask, seg = np.asarray(c.mask), np.asarray(c.part)

        def on_part(poses):
            return metrics.task_compliance(case.obj, np.stack(poses), case.record.part, rot0, sdf=sdf).pads_on_part

        def centroid(m):
            return cloud[m].mean(0) if m.any() else point

        z = rot0[:, 2]
        near = lambda r: np.linalg.norm(cloud - point, axis=-1) < r  # noqa: E731
        if mask.any():
            pts = cloud[mask]
            medoid = pts[np.argmin(np.linalg.norm(pts[:, None] - pts[None], axis=-1).sum(1))]
        else:
            medoid = point
        centres = {"target: P_region, D_direct": point, "centre: cloud centroid within 2 cm": centroid(near(0.02)),
                   "centre: cloud centroid within 3 cm": centroid(near(0.03)),
                   "centre: mean finger-segment contact": centroid(mask & (seg >= FINGER_SEGMENTS_FROM)),
                   "centre: contact medoid": medoid,
                   "centre: 1 cm deeper": point + 0.01 * z, "centre: 2 cm deeper": point + 0.02 * z,
                   "centre: 1 cm shallower": point - 0.01 * z, "centre: 2 cm shallower": point - 0.02 * z}
        ok = on_part([hand_pose(rot0, p) for p in centres.values()])
        for name, v in zip(centres, ok):
            put(name, v)
        rots = [rolled(rot0, r) for r in ROLLS]
        poses = np.stack([hand_pose(r, point) for r in rots])
        by_roll = on_part(list(poses))
        roll_grid.append(by_roll)
        put("roll: the local thin direction (PCA, 3 cm)", by_roll[list(ROLLS).index(thin_roll(cloud, point, rot0))])
        put("roll: best by the labels (upper bound)", by_roll.any())
        pj = jnp.asarray(poses, jnp.float32)
        cj = jnp.asarray(cloud, jnp.float32)

        def first_points(poses):  # the pads' first cloud points (R, 2), whether met, the farther one's distance to P_region
            i, h = (np.asarray(x) for x in pad_points(jnp.asarray(poses, jnp.float32), cj))
            return i, h, np.where(h, np.linalg.norm(cloud[i] - point, axis=-1), 0.1).max(-1)

        idx, hit, to_p = first_points(pj)
        first = cloud[idx]  # (R, 2, 3)
        gap = np.where(hit.all(-1), np.linalg.norm(first[:, 0] - first[:, 1], axis=-1), 0.2)
        to_contacts = np.asarray(pad_contact(pj, cj, jnp.asarray(mask)))
        term = np.asarray(region_term(pj[:, :3, :3], pj[:, :3, 3], cj, jnp.asarray(point, jnp.float32)))
        for name, score in (("narrowest gap between the pads' first points", gap),
                            ("pads' first points nearest P_region", to_p),
                            ("pads' first points nearest the contacts", to_contacts),
                            ("lowest L_pad_region", term)):
            put(f"roll: {name}", by_roll[int(np.argmin(score + lam + 1e-9 * np.arange(len(ROLLS))))])
        segs = cloud_segments.segment_cloud(cloud, seg_cfg)
        num_segments.append(int(segs.max()) + 1)
        at_p = cloud_segments.segment_at(segs, cloud, point)
        by_contacts = cloud_segments.majority_segment(segs, mask) if mask.any() else at_p
        labels = np.asarray(sdf.part_of_primitive)[np.argmin(sdf.per_primitive(cloud), -1)]  # (N,) part index
        for name, ss, s0 in (("both pads' first points in P_region's segment", segs, at_p),
                             ("both pads' first points in the contacts' segment", segs, by_contacts),
                             ("both pads' first points on P_region's part by the labels (upper bound of the rule)",
                              labels, cloud_segments.segment_at(labels, cloud, point))):
            put(f"roll: {name}", by_roll[in_segment_roll(idx, hit, ss, s0, to_p, lam)])
        local = centroid(near(0.03) & (segs == at_p))
        moved = np.stack([hand_pose(r, local) for r in rots])
        idx_m, hit_m, to_p_m = first_points(moved)
        pick = in_segment_roll(idx_m, hit_m, segs, at_p, to_p_m, lam)
        ok_moved = on_part([moved[0], moved[pick]])
        put("centre: centroid of P_region's segment within 3 cm", ok_moved[0])
        put("centre and roll: that centroid, both pads' first points in P_region's segment", ok_moved[1])
    n = len(cases)
    table = ["| target | both pads on the demonstrated part % |", "|---|---|"]
    table += [f"| {name} | {100.0 * np.mean(v):.1f} |" for name, v in rows.items()]
    text = (f"{n} demonstrations of `{args.demos}` ({args.split}); roll penalty {args.roll_penalty:g} m/rad; cloud "
            f"segments: {seg_cfg.neighbours} neighbours, crease {seg_cfg.crease:g}, at least {seg_cfg.min_size} points, "
            f"median {np.median(num_segments):g} segments a cloud (1 in {np.mean(np.array(num_segments) == 1):.0%}).\n\n"
            + "\n".join(table) + "\n")
    if args.sweep:
        text += "\n" + split_failures(json.load(open(args.sweep)), np.array(roll_grid), len(cases)) + "\n"
    print(text)
    if args.report:
        atomic_write_text(args.report, text)
    return {k: 100.0 * float(np.mean(v)) for k, v in rows.items()}


if __name__ == "__main__":
    main()
