"""The grasp discriminator: a short training on a toy set of boxes ranks a centred antipodal
grasp above one in collision and one in empty air; resumable state, files, metrics."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hgd_jax import files, se3
from hgd_jax.nn import discriminator as disc
from hgd_jax.train import discriminator as train

MODEL = disc.small_config()
CFG = train.default_config(batch_objects=4, grasps_per_object=24, learning_rate=3e-3, perturbed_fraction=0.25)
STEPS = 100
APPLY = jax.jit(lambda p, c, x: disc.apply(p, c, x, MODEL))  # one compile for every call below


def box_cloud(rng, half, n=256):
    """n points uniform on the surface of a box of half extents `half` (3,), centred, metres."""
    areas = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]]) * 2
    face = rng.choice(3, n, p=areas / areas.sum())
    pts = rng.uniform(-1, 1, (n, 3)) * half
    sign = rng.choice([-1.0, 1.0], n)
    pts[np.arange(n), face] = sign * half[face]
    return pts.astype(np.float32)


def top_grasp(half, yaw=0.0, offset=(0.0, 0.0, 0.0)):
    """Approach straight down (gripper +z = -z), closing along the box's x axis, grasp centre
    1 cm below the top face plus `offset` (m); the box turned by `yaw` about z."""
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    rot = rz @ np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # x along box x, z down
    centre = rz @ (np.array([0.0, 0.0, half[2] - 0.01]) + np.asarray(offset))
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = centre - rot[:, 2] * 0.1034
    return pose


def toy_object(rng):
    """A box 2-5 cm across x (fits the jaw), its grasps and labels: centred antipodal grasps
    hold; grasps 5-7 cm lower (the palm 1-3 cm into the box) collide; grasps 8-12 cm to the side hold air."""
    half = np.array([rng.uniform(0.01, 0.025), rng.uniform(0.015, 0.04), rng.uniform(0.03, 0.06)])
    yaw = rng.uniform(0, 2 * np.pi)
    poses, labels = [], []
    for _ in range(12):
        poses.append(top_grasp(half, yaw, (0, rng.uniform(-0.6, 0.6) * half[1], rng.uniform(-0.004, 0.004))))
        labels.append(True)
        poses.append(top_grasp(half, yaw, (0, 0, -rng.uniform(0.05, 0.07))))
        labels.append(False)
        d = rng.normal(size=2)
        d = d / np.linalg.norm(d) * rng.uniform(0.08, 0.12)
        poses.append(top_grasp(half, yaw, (d[0], d[1], 0)))
        labels.append(False)
    return box_cloud(rng, half), np.array(poses), np.array(labels), half, yaw


def toy_set(seed, n_objects):
    rng = np.random.default_rng(seed)
    objs = [toy_object(rng) for _ in range(n_objects)]
    clouds = np.stack([o[0] for o in objs])
    poses = np.concatenate([o[1] for o in objs])
    labels = np.concatenate([o[2] for o in objs])
    owner = np.repeat(np.arange(n_objects), [len(o[1]) for o in objs])
    return clouds, owner, poses, labels, objs


@pytest.fixture(scope="module")
def trained():
    clouds, owner, poses, labels, _ = toy_set(0, 12)
    data = train.make_data(clouds, owner, poses, labels)
    opt = train.make_optimizer(CFG)
    state = train.init_state(jax.random.PRNGKey(0), MODEL, opt)
    run = jax.jit(train.make_train_chunk(MODEL, opt, CFG, STEPS // 2))
    key = jax.random.PRNGKey(1)
    state, m1 = run(state, data, key)
    half_state = state
    state, m2 = run(state, data, key)
    return {"state": state, "half": half_state, "data": data, "run": run, "key": key,
            "loss": np.concatenate([np.asarray(m1["loss"]), np.asarray(m2["loss"])])}


def test_training_lowers_the_loss(trained):
    loss = trained["loss"]
    assert np.isfinite(loss).all()
    assert loss[-20:].mean() < 0.5 * loss[:10].mean()


def test_ranks_centred_antipodal_above_collision_and_empty_air(trained):
    params = trained["state"].params
    rng = np.random.default_rng(123)  # held-out boxes
    for _ in range(4):
        half = np.array([rng.uniform(0.012, 0.022), rng.uniform(0.02, 0.035), rng.uniform(0.035, 0.055)])
        yaw = rng.uniform(0, 2 * np.pi)
        cloud = box_cloud(rng, half)
        poses = np.stack([top_grasp(half, yaw), top_grasp(half, yaw, (0, 0, -0.06)),
                          top_grasp(half, yaw, (0.1, 0.0, 0.0))])
        logit = np.asarray(APPLY(params, jnp.asarray(cloud), jnp.asarray(poses, jnp.float32)))
        assert logit[0] > logit[1] and logit[0] > logit[2], logit


def test_resume_from_a_saved_state_gives_the_same_parameters(trained, tmp_path):
    path = str(tmp_path / "state.npz")
    train.save_state(path, trained["half"], trained["key"], MODEL, CFG, extra={"note": "half"})
    state, key, mcfg, tcfg, record = train.load_state(path)
    assert mcfg == MODEL and tcfg == CFG and record["step"] == STEPS // 2 and int(state.step) == STEPS // 2
    state, _ = trained["run"](state, trained["data"], key)
    for a, b in zip(jax.tree_util.tree_leaves(state.params), jax.tree_util.tree_leaves(trained["state"].params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


def test_params_file_round_trip_and_damaged_file(trained, tmp_path):
    path = str(tmp_path / "disc.npz")
    train.save_params(path, trained["state"].params, MODEL, meta={"auc": 1.0})
    params, cfg, meta = train.load_params(path)
    assert cfg == MODEL and meta == {"auc": 1.0}
    cloud, poses = trained["data"].clouds[0], trained["data"].poses[:3]
    np.testing.assert_array_equal(np.asarray(APPLY(params, cloud, poses)),
                                  np.asarray(APPLY(trained["state"].params, cloud, poses)))
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not an npz")
    with pytest.raises(files.FileFormatError):
        train.load_params(str(bad))


def test_perturbed_copies_are_labelled_only_where_geometry_is_certain():
    rng = np.random.default_rng(5)
    half = np.array([0.02, 0.03, 0.05])
    cloud = jnp.asarray(box_cloud(rng, half, 512))
    poses = jnp.asarray(np.stack([top_grasp(half), top_grasp(half, 0, (0, 0, -0.06)),
                                  top_grasp(half, 0, (0.12, 0, 0))]), jnp.float32)
    fail = np.asarray(jax.jit(train.certain_failure)(poses, cloud, 0.003, 0.005))
    assert fail.tolist() == [False, True, True]  # the held grasp is not a certain failure
    moved = jax.jit(train.perturb)(jax.random.PRNGKey(0), poses, 0.03, 0.5)
    assert bool(jnp.all(se3.is_rigid(moved)))
    shift = np.linalg.norm(np.asarray(moved[:, :3, 3] + moved[:, :3, 2] * 0.1034 - poses[:, :3, 3]
                                      - poses[:, :3, 2] * 0.1034), axis=-1)
    assert (shift <= 0.03 + 1e-5).all()


def test_metrics():
    assert train.roc_auc([0.9, 0.8, 0.1, 0.2], [1, 1, 0, 0]) == 1.0
    assert train.roc_auc([0.1, 0.2, 0.9, 0.8], [1, 1, 0, 0]) == 0.0
    assert train.roc_auc([0.5, 0.5], [1, 0]) == 0.5
    assert np.isnan(train.roc_auc([0.5, 0.4], [1, 1]))
    p = train.precision_at_top1([0.9, 0.1, 0.2, 0.8], [0, 1, 1, 1], ["a", "a", "b", "b"])
    assert p["top1"] == 50.0 and p["groups"] == 2 and p["base"] == 75.0 and p["oracle"] == 100.0


def test_bad_inputs_raise():
    with pytest.raises(ValueError):
        train.make_data(np.zeros((2, 10, 3)), [0, 1], np.tile(np.eye(4), (2, 1, 1)), [True, True])
    with pytest.raises(ValueError):
        train.make_data(np.zeros((2, 10, 3)), [0, 2], np.tile(np.eye(4), (2, 1, 1)), [True, False])
    params = jax.eval_shape(lambda: disc.init(jax.random.PRNGKey(0), MODEL))
    with pytest.raises(ValueError):
        jax.eval_shape(lambda p: disc.apply(p, jnp.zeros((10, 2)), jnp.tile(jnp.eye(4), (2, 1, 1)), MODEL), params)
    with pytest.raises(ValueError):
        jax.eval_shape(lambda p: disc.apply(p, jnp.zeros((10, 3)), jnp.zeros((2, 3, 4)), MODEL), params)
