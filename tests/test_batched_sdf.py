"""BatchedSDF and the antipodal sampler built on it give ObjectSDF's numbers bit for bit: the
fast routes against the plain per-primitive evaluation they replace (written out below)."""
import numpy as np
import pytest

from hgd_jax import gripper
from hgd_jax.objects import ObjectSDF, make_object, object_bounds
from hgd_jax.objects import antipodal as ap
from hgd_jax.objects.batched_sdf import SMALL, BatchedSDF, blocked
from hgd_jax.objects.pointcloud import _as_rng, _Surface
from hgd_jax.shapes import CompoundObject, Primitive

# --------------------------------------------------------------------------- plain reference


def _exit_points(sdf, p, d, max_dist, min_step, bisect=24):
    n = len(p)
    t, lo, ok, active = np.full(n, 1e-5), np.zeros(n), np.zeros(n, bool), np.arange(n)
    while len(active):
        s = sdf(p[active] + t[active, None] * d[active])
        out = s >= 0
        ok[active[out]] = True
        step = np.maximum(-s, min_step)
        lo[active[~out]] = t[active[~out]]
        t[active[~out]] += step[~out]
        active = active[~out]
        active = active[t[active] <= max_dist + min_step]
    hi = t.copy()
    for _ in range(bisect):
        mid = 0.5 * (lo + hi)
        inside = sdf(p + mid[:, None] * d) < 0
        lo, hi = np.where(inside, mid, lo), np.where(inside, hi, mid)
    return hi, ok & (hi <= max_dist)


def _hand_contains(poses, pts, margin=0.0):
    local = np.matmul(pts[None] - poses[:, None, :3, 3], poses[:, :3, :3])
    near = np.all(np.abs(local - [0.0, 0.0, 0.06]) < [0.11, 0.035, 0.06 + margin], -1)
    inside = np.zeros(near.shape, bool)
    for c, h in ap.GRIPPER_BOXES:
        inside |= np.all(np.abs(local - c) < h + margin, axis=-1)
    return (near & inside).any(-1)


def _hand_penetrates(sdf, poses):
    x = (np.matmul(ap.hand_surface_points(), np.swapaxes(poses[:, :3, :3], 1, 2)) + poses[:, None, :3, 3]).reshape(-1, 3)
    near = np.all((x > sdf.bounds[0]) & (x < sdf.bounds[1]), -1)
    inside = np.zeros(len(x), bool)
    if near.any():
        inside[near] = sdf(x[near]) < 0
    return inside.reshape(len(poses), -1).any(-1)


def _sample_antipodal(obj, num, seed, cfg):
    """Every pair of every round marched, bisected and collision-tested, then truncated."""
    rng, surf = _as_rng(seed), _Surface(obj)
    sdf = surf.sdf
    coll = surf.sample(cfg.collision_points, rng)[0] if cfg.reject_collisions else None
    out, have = [], 0
    for _ in range(cfg.max_rounds):
        if have >= num:
            break
        p, n, idx = surf.sample(cfg.batch, rng)
        if len(p) == 0:
            continue
        dist, ok = _exit_points(sdf, p, -n, cfg.max_width, cfg.min_step)
        q = p - dist[:, None] * n
        nq = sdf.normal(q)
        ok &= (dist >= cfg.min_width) & (np.einsum("ij,ij->i", nq, -n) >= np.cos(cfg.cone_angle))
        if not ok.any():
            continue
        p, q, n, nq, idx = p[ok], q[ok], n[ok], nq[ok], idx[ok]
        poses, depth = ap._random_frames(p, q, rng, cfg)
        keep = np.ones(len(p), bool)
        if cfg.reject_collisions:
            keep = ~_hand_contains(poses, coll, cfg.collision_margin)
            if keep.any():
                keep[keep] = ~_hand_penetrates(sdf, poses[keep])
        if not keep.any():
            continue
        q_part = sdf.part_of_primitive[np.abs(sdf.per_primitive(q[keep])).argmin(-1)]
        out.append((poses[keep], np.stack([p[keep], q[keep]], 1), np.stack([n[keep], nq[keep]], 1),
                    np.linalg.norm(q[keep] - p[keep], axis=-1), depth[keep],
                    np.stack([sdf.part_of_primitive[idx[keep]], q_part], 1).astype(np.int32)))
        have += int(keep.sum())
    return [np.concatenate(f)[:num] for f in zip(*out)]


# --------------------------------------------------------------------------- tests


@pytest.fixture(scope="module")
def vessel():
    """Overlapping boxes, a rotated box, a capsule, a sphere and convex hulls (one rotated)."""
    rng = np.random.default_rng(3)
    hull = lambda: rng.normal(size=(40, 3)) * [0.02, 0.015, 0.03]  # noqa: E731
    prims = (Primitive("box", (0.04, 0.03, 0.005), (0, 0, -0.03), (1, 0, 0, 0), part="base"),
             Primitive("box", (0.005, 0.03, 0.03), (0.035, 0, 0), (0.96, 0, 0.28, 0), part="wall"),
             Primitive("capsule", (0.006, 0.03), (-0.03, 0, 0.01), (0.7071, 0.7071, 0, 0), part="handle"),
             Primitive("sphere", (0.012,), (0, 0.025, 0.02), (1, 0, 0, 0), part="knob"),
             Primitive("convex", (), (0, 0, 0.01), (1, 0, 0, 0), hull(), part="body"),
             Primitive("convex", (), (0.01, -0.02, 0.0), (0.9, 0.1, 0.3, 0.3), hull(), part="body"))
    return CompoundObject("test_vessel", "vessel", prims)


@pytest.mark.parametrize("n", [1, 2, 5, SMALL - 1, SMALL, 3000])
def test_depth_inside_values_normals_are_objectsdf_bits(vessel, n):
    sdf = ObjectSDF(vessel)
    fast = BatchedSDF(sdf)
    lo, hi = object_bounds(vessel)
    x = np.random.default_rng(n).uniform(lo - 0.01, hi + 0.01, (n, 3))
    full = ObjectSDF(vessel)(np.concatenate([x, x]))[:n]  # rows of a call of two or more rows
    neg = full < 0
    assert 0 < neg.sum() < n or n < SMALL
    d = fast.depth(x)
    np.testing.assert_array_equal(d[neg], full[neg])
    assert np.all(d[~neg] >= 0)
    np.testing.assert_array_equal(fast.inside(x), neg)
    np.testing.assert_array_equal(fast.values(x), full)
    np.testing.assert_array_equal(fast.normal(x), sdf.normal(np.concatenate([x, x]))[:n])
    np.testing.assert_array_equal(fast.per_primitive(x), sdf.per_primitive(np.concatenate([x, x]))[:n])
    if n == 1:  # a one-row call is ObjectSDF's own one-row call
        np.testing.assert_array_equal(fast.depth(x, single=True), sdf(x))
        np.testing.assert_array_equal(fast.normal(x, single=True), sdf.normal(x))


def test_ball_holds_the_object_and_blocks_keep_two_rows(vessel):
    fast = BatchedSDF(ObjectSDF(vessel))
    pts = _Surface(vessel).sample(4000, np.random.default_rng(0))[0]
    assert np.linalg.norm(pts - fast.centre, axis=-1).max() <= fast.radius
    seen = []
    out = blocked(lambda a: seen.append(len(a)) or a[:, 0], np.arange(3 * 4097.0).reshape(-1, 3), 100_000)
    np.testing.assert_array_equal(out, np.arange(4097) * 3.0)
    assert min(seen) >= 2 and len(seen) > 1


@pytest.mark.parametrize("margin", [-5e-4, 0.0, 0.004])
def test_hand_tests_match_the_plain_ones(vessel, margin):
    sdf = ObjectSDF(vessel)
    rng = np.random.default_rng(1)
    p = rng.normal(size=(160, 3)) * 0.04  # grasp centres in and around the object
    q = p + rng.normal(size=(160, 3)) * 0.03
    poses = ap.grasp_poses(p, q, rng.uniform(0, 6.3, 160), rng.uniform(-0.03, 0.03, 160), rng.random(160) < 0.5)
    pts = _Surface(vessel).sample(500, rng)[0]
    hit = ap.hand_contains(poses, pts, margin)
    np.testing.assert_array_equal(hit, _hand_contains(poses, pts, margin))
    assert 0.05 < hit.mean() < 0.95
    one = ap.hand_contains(poses, pts[:1], margin)  # a single point (a one-row product)
    np.testing.assert_array_equal(one, _hand_contains(poses, pts[:1], margin))
    pen = ap.hand_penetrates(sdf, poses)
    np.testing.assert_array_equal(pen, _hand_penetrates(sdf, poses))
    assert 0.05 < pen.mean() < 0.95


@pytest.mark.parametrize("obj, num, cfg", [
    ("mug", 100, ap.default_config(batch=1024, max_rounds=6)),  # stops inside the first round
    ("hammer", 60, ap.default_config(batch=64, collision_margin=0.002)),
    ("knife", 5, ap.default_config(batch=1, max_rounds=30)),  # one-point rounds
    ("vessel", 40, ap.default_config(batch=96, reject_collisions=False)),
])
def test_sampler_candidates_are_the_plain_samplers_bits(vessel, obj, num, cfg):
    shape = vessel if obj == "vessel" else make_object(obj, 1)
    got = ap.sample_antipodal(shape, num, seed=[4, 2], config=cfg)
    want = _sample_antipodal(shape, num, [4, 2], cfg)
    assert len(got) == len(want[0]) > 0
    for field, w in zip(("poses", "contacts", "normals", "widths", "depth", "parts"), want):
        np.testing.assert_array_equal(getattr(got, field), w, err_msg=field)
    assert np.all(got.widths <= gripper.MAX_OPENING)
