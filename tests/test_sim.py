"""Tests of the MJX grasp-success check (CPU, small batches; one compile per checker)."""
import chex
import numpy as np
import pytest
import trimesh

from hgd_jax import sim
from hgd_jax.shapes import CompoundObject, Primitive
from hgd_jax.sim import objects, protocol

BOX = CompoundObject("box", "box", (Primitive("box", (0.02, 0.02, 0.04)),))  # 4 x 4 x 8 cm, 150 kg/m^3
BAR = CompoundObject("bar", "bar", (Primitive("box", (0.15, 0.02, 0.02)),), density=2000.0)  # 30 cm, ~1 kg
TOP_DOWN_X = np.diag([1.0, -1.0, -1.0])  # approach -z (from above), close along object x
TOP_DOWN_Y = np.stack([[0, 1, 0], [1, 0, 0], [0, 0, -1.0]], 1)  # approach -z, close along object y
SIDE = np.stack([[0, 1, 0], [0, 0, 1], [1, 0, 0.0]], 1)  # approach +x, close along y


def grasp(rot, centre):
    """Pose whose grasp centre (0, 0, 0.1034 in the gripper frame) lies at `centre` (object frame)."""
    h = np.eye(4)
    h[:3, :3] = rot
    h[:3, 3] = np.asarray(centre, float) - rot @ np.array([0, 0, 0.1034])
    return h


CASES = [  # (object index, pose, expected outcome)
    (0, grasp(TOP_DOWN_X, [0, 0, 0]), sim.SUCCESS),
    (0, grasp(TOP_DOWN_X, [0, 0.10, 0]), sim.NO_CONTACT),  # same grasp 10 cm away, in air
    (0, grasp(TOP_DOWN_X, [0, 0, -0.044]), sim.COLLISION),  # palm through the box
    (1, grasp(TOP_DOWN_Y, [0, 0, 0]), sim.SUCCESS),  # heavy bar, centre
    (1, grasp(TOP_DOWN_Y, [0.148, 0, 0]), sim.SLIPPED),  # heavy bar, very edge
    (0, grasp(SIDE, [0, 0, 0.01]), sim.SUCCESS),
    (0, grasp(TOP_DOWN_X @ np.diag([-1.0, -1.0, 1.0]), [0, 0, 0]), sim.SUCCESS),  # half turn about approach
    (0, grasp(TOP_DOWN_X, [0, 0, 0]), sim.SUCCESS),  # repeat of case 0
]
IDX = np.array([c[0] for c in CASES])
POSES = np.stack([c[1] for c in CASES])
EXPECTED = np.array([c[2] for c in CASES])


@pytest.fixture(scope="module")
def checker():
    return sim.make_checker([BOX, BAR], sim.default_config(chunk_size=8))


@pytest.fixture(scope="module")
def result(checker):
    return checker.check(IDX, POSES)


def test_outcomes(result):
    chex.assert_shape(result.outcome, (len(CASES),))
    chex.assert_tree_all_finite([result.displacement_closing, result.displacement_shaking])
    names = [sim.OUTCOME_NAMES[o] for o in result.outcome]
    assert list(result.outcome) == list(EXPECTED), names


@pytest.mark.parametrize("n", [5, 7])
def test_smaller_batches_reuse_the_compiled_chunk(checker, result, n):
    # fewer grasps than the chunk (8) run padded to the next power of two (8): no new
    # compilation, and the padding does not change the real grasps' outcomes
    size = protocol._chunk._cache_size()
    r = checker.check(IDX[:n], POSES[:n], prescreen=False)
    assert protocol._chunk._cache_size() == size
    assert list(r.outcome) == list(EXPECTED[:n])
    np.testing.assert_allclose(r.displacement_shaking, result.displacement_shaking[:n], atol=1e-6)


def test_chunk_size_does_not_change_results(checker, result):
    # each grasp is its own vmapped simulation: chunks of 4 (the CPU-safe rule shortens chunks)
    # give the chunk-of-8 results
    r = checker.check(IDX, POSES, chunk_size=4)
    assert list(r.outcome) == list(result.outcome)
    for name in sim.GraspResult._fields[1:]:
        np.testing.assert_allclose(getattr(r, name), getattr(result, name), atol=1e-5, err_msg=name)


def test_prescreen_gives_the_same_results(checker, result):
    # the default check runs only the 7 non-colliding grasps through the protocol
    full = checker.check(IDX, POSES, prescreen=False)
    assert list(full.outcome) == list(result.outcome)
    for name in sim.GraspResult._fields:
        np.testing.assert_allclose(getattr(full, name), getattr(result, name), atol=1e-6, err_msg=name)


def test_collisions_skip_the_protocol(checker, monkeypatch):
    calls = []
    run = checker._fn
    monkeypatch.setattr(checker, "_fn", lambda *a: calls.append(len(a[0])) or run(*a))
    coll = np.repeat(POSES[2:3], 3, 0)  # palm through the box, three times
    r = checker.check(np.zeros(3, int), coll)
    assert calls == [] and list(r.outcome) == [sim.COLLISION] * 3
    assert np.all(r.penetration > sim.default_config().collision_depth) and np.all(r.displacement_shaking == 0)
    r = checker.check(IDX, POSES)
    assert calls == [8]  # one padded chunk for the 7 free grasps
    assert r.outcome.dtype == np.int32 and checker.check(IDX[:0], POSES[:0]).outcome.shape == (0,)


@pytest.mark.parametrize("safe, warns", [(8, False), (4, True)])
def test_chunks_above_the_cpu_safe_size_warn(checker, monkeypatch, recwarn, safe, warns):
    # where jaxlib's CPU LAPACK can deadlock (hgd_jax.sim.cpu_deadlock), a chunk longer than the
    # safe size warns; the 7 free grasps run as one chunk of 8
    from hgd_jax.sim import cpu_deadlock
    monkeypatch.setattr(cpu_deadlock, "CPU_SAFE_CHUNK", safe)
    monkeypatch.setattr(cpu_deadlock, "may_deadlock", lambda backend=None, version=None: True)
    r = checker.check(IDX, POSES)
    hits = [w for w in recwarn if issubclass(w.category, RuntimeWarning) and "deadlock" in str(w.message)]
    assert len(hits) == int(warns) and list(r.outcome) == list(EXPECTED)
    if warns:
        assert f"chunk_size={safe}" in str(hits[0].message) and hits[0].filename == __file__


def test_held_grasp_is_quiet(result):
    # a centred antipodal grasp barely moves the box and the fingers rest on its faces
    assert result.displacement_closing[0] < 0.005
    assert result.displacement_shaking[0] < 0.01
    assert abs(result.opening[0] - 0.04) < 0.004
    # the edge grasp on the heavy bar moves it a lot relative to the hand
    assert result.displacement_shaking[4] > sim.default_config().slip_distance or result.rotation_shaking[4] > 0.785


def test_deterministic(checker, result):
    again = checker.check(IDX, POSES)
    for a, b in zip(result, again):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(result.displacement_shaking[0], result.displacement_shaking[7], atol=1e-6)


def test_models_are_stacked(checker):
    assert checker.model.geom_size.shape[0] == 2  # per-object field
    assert checker.model.body_mass.shape[0] == 2
    assert checker.model.body_mass[1, checker.index.obj_body] > 10 * checker.model.body_mass[0, checker.index.obj_body]


def test_agrees_with_plain_mujoco(result):
    ref = np.empty(len(CASES), int)
    for i, obj in enumerate((BOX, BAR)):
        sel = IDX == i
        ref[sel] = sim.reference_check(obj, POSES[sel]).outcome
    assert list(ref) == list(result.outcome)


def test_bad_input(checker):
    bad = POSES[:2].copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        checker.check(IDX[:2], bad)
    scaled = POSES[:2].copy()
    scaled[1, :3, :3] *= 1.2
    with pytest.raises(ValueError, match="rigid"):
        checker.check(IDX[:2], scaled)
    with pytest.raises(ValueError, match="rigid"):
        sim.reference_check(BOX, scaled)
    with pytest.raises(ValueError, match="shape"):
        checker.check(IDX[:2], POSES[:2, :3])
    with pytest.raises(ValueError, match="obj_index"):
        checker.check(np.array([0, 2]), POSES[:2])
    with pytest.raises(ValueError, match="obj_index"):
        checker.check(np.array([0.0, 1.0]), POSES[:2])
    with pytest.raises(ValueError):
        sim.default_config(timestep=-0.001)
    with pytest.raises(ValueError):
        sim.default_config(gravity_dir=(0.0, 0.0, -2.0))
    with pytest.raises(ValueError, match="min_mass"):
        sim.default_config(min_mass=float("nan"))
    assert sim.parse_overrides(["min_mass=0", "contact_midpoint=false", "contact_solref=0.02,1"]) == dict(
        min_mass=0.0, contact_midpoint=False, contact_solref=(0.02, 1.0))
    for bad in (["min_mass"], ["no_such_field=1"], ["contact_midpoint=maybe"], ["substeps=two"]):
        with pytest.raises(ValueError):
            sim.parse_overrides(bad)


def _l_shape():
    a = trimesh.creation.box((0.12, 0.03, 0.03))
    b = trimesh.creation.box((0.03, 0.03, 0.09))
    b.apply_translation((-0.045, 0, 0.06))
    return trimesh.util.concatenate([a, b])


def test_from_trimesh_hulls():
    box = sim.from_trimesh(trimesh.creation.box((0.04, 0.04, 0.08)), max_hulls=4)
    assert len(box.primitives) == 1 and box.primitives[0].kind == "convex"
    np.testing.assert_allclose(np.abs(box.primitives[0].vertices).max(0), [0.02, 0.02, 0.04], atol=1e-9)
    sphere = sim.from_trimesh(trimesh.creation.icosphere(3, radius=0.03), max_vertices=24)
    v = sphere.primitives[0].vertices  # a convex mesh is one hull; CoACD's vertices lie on the surface to 0.1 mm
    assert len(sphere.primitives) == 1 and len(v) <= 24 and np.allclose(np.linalg.norm(v, axis=1), 0.03, atol=1e-4)
    ell = sim.from_trimesh(_l_shape(), max_hulls=6, max_vertices=16, density=300.0)
    assert 2 <= len(ell.primitives) <= 6 and ell.density == 300.0  # the two bars, the corner left empty
    assert all(len(p.vertices) <= 16 for p in ell.primitives)
    mp = objects.mass_properties(ell, sim.default_config())
    assert mp["mass"] == pytest.approx(300.0 * (0.12 * 0.03 * 0.03 + 0.03 * 0.03 * 0.09), rel=0.05)
    with pytest.raises(ValueError):
        sim.from_trimesh(np.zeros((3, 3)))


def test_mesh_object_in_mjx():
    mesh_box = sim.from_trimesh(trimesh.creation.box((0.04, 0.04, 0.08)))
    poses = np.stack([grasp(TOP_DOWN_X, [0, 0, 0]), grasp(TOP_DOWN_X, [0, 0.1, 0]), grasp(TOP_DOWN_X, [0, 0, -0.044])])
    res = sim.check_grasps(mesh_box, poses, sim.default_config(chunk_size=3))
    ref = sim.reference_check(mesh_box, poses)
    assert list(res.outcome) == [sim.SUCCESS, sim.NO_CONTACT, sim.COLLISION]
    assert list(ref.outcome) == list(res.outcome)


def test_layout_padding():
    mug = CompoundObject("mug", "mug", (Primitive("box", (0.03, 0.03, 0.04)),
                                        Primitive("capsule", (0.008, 0.02), (0.045, 0, 0), part="handle")))
    lay = objects.Layout.union([BOX, mug])
    assert lay.counts == (1, 0, 1, 0)
    cfg = sim.default_config(min_mass=0.0)  # BOX's 19.2 g from its density alone
    m_box = protocol.build_mj_model(BOX, cfg, lay)
    m_mug = protocol.build_mj_model(mug, cfg, lay)
    assert m_box.ngeom == m_mug.ngeom and list(m_box.geom_type) == list(m_mug.geom_type)
    # padding geoms add no mass
    assert m_box.body_mass[-1] == pytest.approx(150.0 * 0.04 * 0.04 * 0.08)


@pytest.mark.parametrize("min_mass", [0.0, 0.02, 0.05])
def test_light_objects_are_simulated_at_min_mass(min_mass):
    light = CompoundObject("l", "box", (Primitive("box", (0.05, 0.004, 0.01), (0.01, 0.0, 0.0)),
                                        Primitive("box", (0.01, 0.01, 0.01), (-0.05, 0.0, 0.0))))  # 3.6 g at 150
    cfg = sim.default_config(min_mass=min_mass)
    own = objects.mass_properties(light, sim.default_config(min_mass=0.0))
    mp = objects.mass_properties(light, cfg)
    assert own["mass"] == pytest.approx(150.0 * (0.1 * 0.008 * 0.02 + 0.02 ** 3))
    assert mp["density_mass"] == pytest.approx(own["mass"])
    assert mp["mass"] == pytest.approx(max(min_mass, own["mass"]))
    # as if the density were higher: inertia by the same factor, same centre of mass and axes
    np.testing.assert_allclose(mp["inertia"], own["inertia"] * mp["mass"] / own["mass"], rtol=1e-12)
    np.testing.assert_array_equal(mp["com"], own["com"])
    np.testing.assert_array_equal(mp["iquat"], own["iquat"])
    assert protocol.build_mj_model(light, cfg).body_mass[-1] == pytest.approx(mp["mass"])
    heavy = objects.mass_properties(BAR, cfg)  # ~1 kg: untouched
    assert heavy["mass"] == heavy["density_mass"] == pytest.approx(2000.0 * 0.3 * 0.04 * 0.04)



def test_checkers_of_one_layout_share_one_compiled_function(checker, result):
    # boxes of other sizes than BOX, each with BAR: new models, the layout and config of the
    # module's checker -> its compiled functions serve them (no compilation at all), and each
    # checker still simulates its own object
    cfg = checker.config
    small = CompoundObject("b1", "box", (Primitive("box", (0.02, 0.025, 0.04)),))
    wide = CompoundObject("b2", "box", (Primitive("box", (0.06, 0.025, 0.04)),))  # 12 cm: wider than the hand opens
    poses = np.stack([grasp(TOP_DOWN_X, [0, 0, 0])] * 2)
    sizes = protocol._start_penetration._cache_size(), protocol._chunk._cache_size()
    r_small = sim.make_checker([small, BAR], cfg).check(np.zeros(2, np.int64), poses)
    r_wide = sim.make_checker([wide, BAR], cfg).check(np.zeros(2, np.int64), poses)
    assert (protocol._start_penetration._cache_size(), protocol._chunk._cache_size()) == sizes
    assert list(r_small.outcome) == [sim.SUCCESS] * 2
    assert list(r_wide.outcome) == [sim.COLLISION] * 2


@pytest.mark.parametrize("n, chunk, lengths", [
    (37, 16, [16, 16, 8]),   # the remainder (5) runs padded to 8, not to a whole chunk
    (33, 16, [16, 16, 2]),   # at least an eighth of a chunk: few compiled shapes
    (64, 16, [16] * 4),
    (5, 16, [8]),            # fewer than a chunk: the next power of two
    (1, 16, [1]),
])
def test_chunks_pad_only_the_remainder(n, chunk, lengths):
    seen = []

    def fn(i, x):
        seen.append(len(i))
        return {"i": i, "x": 2 * x}

    i, x = np.arange(n), np.linspace(0.0, 1.0, n)
    out = protocol.run_chunks(fn, (i, x), chunk)
    assert seen == lengths
    np.testing.assert_array_equal(out["i"], i)
    np.testing.assert_allclose(out["x"], 2 * x, rtol=1e-6)
