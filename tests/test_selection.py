"""Selection among guided candidates: verified selection never returns a candidate the check
fails while a checked one holds; the pad-contact term; jit and vmap over objects."""
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hgd_jax import selection
from hgd_jax.diffusion import guidance
from hgd_jax.nn import discriminator as disc

SUCCESS, COLLISION, NO_CONTACT = 0, 1, 2
K = 16


def box_cloud(rng, centre, half, n):
    areas = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]])
    face = rng.choice(3, n, p=areas / areas.sum())
    pts = rng.uniform(-1, 1, (n, 3)) * half
    pts[np.arange(n), face] = rng.choice([-1.0, 1.0], n) * half[face]
    return (pts + centre).astype(np.float32)


def two_part_object(rng, n=384):
    """A handle (box 2 cm thick, centred at z = +0.06) on a body (box 6 x 3 cm, centred at z = 0):
    cloud (n, 3) and the part of each point (0 handle, 1 body)."""
    handle = box_cloud(rng, np.array([0.0, 0.0, 0.06]), np.array([0.01, 0.015, 0.03]), n // 2)
    body = box_cloud(rng, np.zeros(3), np.array([0.03, 0.015, 0.03]), n - n // 2)
    return np.concatenate([handle, body]), np.repeat([0, 1], [n // 2, n - n // 2])


def side_grasp(centre, yaw=0.0):
    """Approach along -y (gripper z = +y... pointing into the object from -y), closing along x,
    grasp centre at `centre` (m)."""
    c, s = np.cos(yaw), np.sin(yaw)
    x = np.array([c, 0.0, s])
    z = np.array([0.0, 1.0, 0.0])
    rot = np.stack([x, np.cross(z, x), z], -1)
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = np.asarray(centre) - rot[:, 2] * 0.1034
    return pose


class FakeResult(NamedTuple):
    outcome: jax.Array


def make_fake_check(clouds):
    """A jittable stand-in for the MJX check over objects of `clouds` (O, N, 3): collision when
    a cloud point lies 1 mm inside the open hand, success when both pads meet the cloud, else
    no contact."""
    clouds = jnp.asarray(clouds)

    def check(obj_index, poses):
        def one(i, pose):
            cloud = clouds[i]
            pen = guidance.penetration(pose[:3, :3], pose[:3, 3], cloud)
            _, hit = selection.pad_contact_points(pose[None], cloud, 0.0)
            return jnp.where(pen > 0.001, COLLISION, jnp.where(jnp.all(hit), SUCCESS, NO_CONTACT))
        return FakeResult(jax.vmap(one)(jnp.broadcast_to(obj_index, poses.shape[:1]), poses).astype(jnp.int32))
    return check


def candidates(rng, k=K):
    """Side grasps around the object: some centred on it (hold), some 3 cm deeper (palm in the
    object), some 15 cm off (air)."""
    out = []
    for _ in range(k):
        kind = rng.integers(3)
        centre = np.array([rng.uniform(-0.01, 0.01), 0.0, rng.uniform(-0.02, 0.07)])
        if kind == 1:
            centre[1] += 0.045
        elif kind == 2:
            centre[0] += 0.15
        out.append(side_grasp(centre, rng.uniform(-0.3, 0.3)))
    return np.stack(out).astype(np.float32)


@pytest.fixture(scope="module")
def objects():
    rng = np.random.default_rng(0)
    clouds, masks, grasps, losses = [], [], [], []
    for _ in range(6):
        cloud, part = two_part_object(rng)
        clouds.append(cloud)
        masks.append(part == 0)  # the hand touched the handle
        grasps.append(candidates(rng))
        losses.append(rng.uniform(0, 1, K).astype(np.float32))  # a loss that knows nothing
    return {"clouds": np.stack(clouds), "masks": np.stack(masks), "grasps": np.stack(grasps),
            "losses": np.stack(losses), "rot": np.tile(side_grasp(np.zeros(3))[:3, :3], (6, 1, 1)).astype(np.float32)}


def run_selector(objects, config, knobs=None):
    check = make_fake_check(objects["clouds"])
    sel = selection.make_selector(config, check if config.verify_top else None)
    knobs = selection.default_knobs() if knobs is None else knobs
    fn = jax.jit(jax.vmap(lambda c, m, g, l, r, i: sel(None, c, m, g, l, r, knobs, i)))
    n = len(objects["clouds"])
    out = fn(objects["clouds"], objects["masks"], objects["grasps"], objects["losses"], objects["rot"],
             jnp.arange(n))
    every = check(jnp.repeat(jnp.arange(n), K), objects["grasps"].reshape(-1, 4, 4)).outcome.reshape(n, K)
    return jax.device_get(out), np.asarray(every)


def test_verified_selection_returns_a_holding_grasp_whenever_one_exists(objects):
    cfg = selection.SelectConfig(discriminator=False, pads=True, verify_top=K, num_keep=2)
    out, every = run_selector(objects, cfg)
    assert (every == SUCCESS).any(1).all() and (every == COLLISION).any(1).all()  # the set has both kinds
    for o in range(len(every)):
        assert out.outcome[o, 0] == SUCCESS, (o, every[o])
        assert out.outcome[o, 0] != COLLISION
        np.testing.assert_array_equal(out.outcome[o], every[o, out.index[o]])  # outcomes belong to the kept ones
        assert (out.tier[o] <= 1).all() == ((every[o] == SUCCESS).sum() >= 2)


def test_partial_verification_holds_when_a_checked_candidate_holds(objects):
    m = 4
    cfg = selection.SelectConfig(discriminator=False, pads=False, verify_top=m, num_keep=1)
    out, every = run_selector(objects, cfg)
    knobs = selection.default_knobs()
    for o in range(len(every)):
        score = knobs.loss_weight * objects["losses"][o]
        top = np.argsort(score, kind="stable")[:m]
        if (every[o, top] == SUCCESS).any():
            assert out.outcome[o, 0] == SUCCESS
        else:  # no checked one holds: an unchecked candidate beats a known failure
            assert out.outcome[o, 0] == selection.UNCHECKED


def test_without_verification_the_order_is_the_score(objects):
    cfg = selection.SelectConfig(discriminator=False, pads=True, verify_top=0, num_keep=K)
    out, _ = run_selector(objects, cfg)
    assert (np.diff(out.score, axis=1) >= 0).all()
    assert (out.outcome == selection.UNCHECKED).all() and (out.tier == 2).all()
    assert sorted(out.index[0].tolist()) == list(range(K))


def test_vmap_over_objects_equals_one_object_at_a_time(objects):
    cfg = selection.SelectConfig(discriminator=False, pads=True, verify_top=K, num_keep=1)
    batched, _ = run_selector(objects, cfg)
    check = make_fake_check(objects["clouds"])
    one = jax.jit(lambda c, m, g, l, r, i: selection.make_selector(cfg, check)(
        None, c, m, g, l, r, selection.default_knobs(), i))
    for o in range(len(objects["clouds"])):
        r = one(objects["clouds"][o], objects["masks"][o], objects["grasps"][o], objects["losses"][o],
                objects["rot"][o], o)
        assert int(r.index[0]) == int(batched.index[o, 0]) and int(r.outcome[0]) == int(batched.outcome[o, 0])


def test_pad_term_prefers_both_pads_on_the_touched_part():
    rng = np.random.default_rng(1)
    cloud, part = two_part_object(rng, 768)
    poses = np.stack([side_grasp([0, 0, 0.06]),     # both pads on the handle
                      side_grasp([0, 0, 0.028]),    # centre on the handle's foot, pads on the body's top edge
                      side_grasp([0.2, 0, 0.06])])  # air
    d = np.asarray(jax.jit(selection.pad_contact_distance)(jnp.asarray(poses, jnp.float32), jnp.asarray(cloud),
                                                           jnp.asarray(part == 0), 0.1, 0.002))
    assert d[0] < 0.005 and d[1] > 0.01 and d[2] == pytest.approx(0.1)
    empty = np.asarray(selection.contact_distance(jnp.asarray(cloud), jnp.zeros(len(cloud), bool)))
    assert (empty == 0).all()  # no contacts: the term ranks nothing


def test_discriminator_term_and_bad_config(objects):
    cfg_d = disc.small_config()
    params = jax.jit(disc.init, static_argnums=1)(jax.random.PRNGKey(0), cfg_d)
    cfg = selection.SelectConfig(discriminator=True, pads=False, num_keep=3, disc=cfg_d)
    sel = jax.jit(lambda p, c, m, g, l, r: selection.make_selector(cfg)(p, c, m, g, l, r, selection.default_knobs()))
    out = sel(params, objects["clouds"][0], objects["masks"][0], objects["grasps"][0], objects["losses"][0],
              objects["rot"][0])
    assert out.grasps.shape == (3, 4, 4) and ((out.probability >= 0) & (out.probability <= 1)).all()
    logit = jax.jit(lambda p, c, g: disc.apply(p, c, g, cfg_d))(params, objects["clouds"][0], objects["grasps"][0])
    want = objects["losses"][0] + np.asarray(jax.nn.softplus(-logit))
    np.testing.assert_allclose(np.asarray(out.score), np.sort(want)[:3], rtol=1e-5)
    with pytest.raises(ValueError):
        selection.make_selector(selection.SelectConfig(verify_top=4))
    with pytest.raises(ValueError):
        selection.SelectConfig(num_keep=0)


def test_clearance_ranks_a_held_grasp_above_collisions_and_empty_air(objects):
    """With the clearance terms and no other cue (pads off, a loss that knows nothing), the kept
    grasp of every object holds under the stand-in check whenever one of its candidates does;
    without them the random loss picks failures."""
    knobs = selection.default_knobs(contact_weight=0.0)
    on = selection.SelectConfig(discriminator=False, pads=False, clearance=True, num_keep=1)
    out, every = run_selector(objects, on, knobs)
    kept = every[np.arange(len(every)), out.index[:, 0]]
    assert np.all((every == SUCCESS).any(1))  # the fixture gives every object a holding candidate
    assert np.all(kept == SUCCESS)
    off, _ = run_selector(objects, selection.SelectConfig(discriminator=False, pads=False, num_keep=1), knobs)
    assert np.any(every[np.arange(len(every)), off.index[:, 0]] != SUCCESS)


def test_clearance_terms_of_a_box():
    rng = np.random.default_rng(3)
    cloud = jnp.asarray(box_cloud(rng, np.zeros(3), np.array([0.015, 0.015, 0.03]), 600))
    poses = jnp.asarray(np.stack([side_grasp([0.0, 0.0, 0.0]),            # across the box: clear, both pads meet it
                                  side_grasp([0.0, 0.045, 0.0]),          # 4.5 cm deeper: the hand in it, the pads past it
                                  side_grasp([0.2, 0.0, 0.0])]), jnp.float32)  # 20 cm off: empty air
    pen, empty = jax.jit(selection.clearance_terms)(poses, cloud)
    assert float(pen[0]) < 1e-3 and float(pen[1]) > 5e-3 and float(pen[2]) == 0.0
    np.testing.assert_array_equal(np.asarray(empty), [0.0, 1.0, 1.0])
