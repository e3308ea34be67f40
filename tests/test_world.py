"""The training world: specs, splits, determinism, sizes and simulator-ready objects."""
import dataclasses

import mujoco
import numpy as np
import pytest

from hgd_jax.objects import ObjectSDF, families as fam, make_object, real_meshes, to_trimesh, world
from hgd_jax.objects.geometry import object_bounds, scale_primitive
from hgd_jax.objects.procedural import categories
from hgd_jax.shapes import CompoundObject, Primitive
from hgd_jax.sim import default_config as sim_config
from hgd_jax.sim.mjcf import scene_xml
from hgd_jax.sim.objects import mass_properties, object_xml, validate_object

PRIMITIVE_FAMILIES = [f for f in fam.family_names() if not fam.FAMILIES[f].mesh_based]
CATEGORY_MAX_GEOMS = max(len(make_object(c, 0).primitives) for c in categories())  # procedural.py's own layouts


@pytest.fixture(scope="module")
def specs():
    return {s: world.object_specs(s) for s in world.WORLD_SPLITS}


@pytest.fixture(scope="module")
def sample(specs):
    """Three instances of every primitive family and category, spread over its specs (all splits)."""
    by_family = {}
    for split in world.WORLD_SPLITS:
        for s in specs[split]:
            by_family.setdefault(s.family, []).append(s)
    out = []
    for f, ss in by_family.items():
        if f in ("blob", world.REAL_FAMILY):
            continue
        out += [ss[i] for i in np.linspace(0, len(ss) - 1, 3).astype(int)]
    return [(s, world.make(s)) for s in out]


def test_counts_and_summary(specs):
    summ = world.summary()
    assert summ["train"]["total"] == len(specs["train"]) >= 10_000
    for s in world.WORLD_SPLITS:
        assert summ[s]["total"] == len(specs[s]) > 0
        fams = {x.family for x in specs[s]}
        assert fams == set(summ[s]) - {"total"}
    assert 0.03 < summ["blob_fraction"] < 0.1
    assert len(specs["real_val"]) == len(real_meshes.names())
    assert set(world.families()) >= {x.family for ss in specs.values() for x in ss}


def test_splits_are_disjoint_and_hold_out_whole_families(specs):
    ids = [x.object_id for ss in specs.values() for x in ss]
    assert len(ids) == len(set(ids))
    fam_of = {s: {x.family for x in specs[s]} for s in world.WORLD_SPLITS}
    assert fam_of["val"] == fam_of["test"] == fam_of["train"]  # held-out instances of training families
    for held in ("val_families", "test_families", "real_val"):
        assert not fam_of[held] & fam_of["train"]
    assert not fam_of["val_families"] & fam_of["test_families"]
    cfg = world.default_config()
    assert fam_of["val_families"] == set(cfg.val_families) and fam_of["test_families"] == set(cfg.test_families)
    assert {f in categories() for f in cfg.val_families + cfg.test_families} == {True, False}  # both kinds held out
    for s in ("train", "val", "test", "val_families", "test_families"):
        for x in specs[s][::97]:
            assert x.split == s and x.object_id == f"{x.family}/{x.seed:07d}"
            assert x.seed // world.SPLIT_SEED_RANGE == world.WORLD_SPLITS.index(s)


def test_specs_are_deterministic_and_growing_a_split_keeps_its_instances(specs):
    assert world.object_specs("val") == specs["val"]
    small = world.default_config(category_counts=(5, 2, 2))
    sub = [x for x in world.object_specs("train", small) if x.family == "mug"]
    full = [x for x in specs["train"] if x.family == "mug"]
    assert sub == full[:5]
    assert world.make(sub[3], small) == world.make(full[3])


@pytest.mark.parametrize("family", PRIMITIVE_FAMILIES + ["mug", "stapler"])
def test_same_spec_same_object(family, specs):
    s = next(x for ss in specs.values() for x in ss if x.family == family)
    a, b = world.make(s), world.make(s)
    assert a == b and a.name == s.object_id and a.category == family
    for pa, pb in zip(a.primitives, b.primitives):
        if pa.kind == "convex":
            np.testing.assert_array_equal(pa.vertices, pb.vertices)
    other = world.make(world.ObjectSpec(f"{family}/{s.seed + 1:07d}", family, s.split, s.seed + 1))
    assert object_bounds(a).tolist() != object_bounds(other).tolist()


def test_sizes_masses_and_geoms_of_a_sample(sample):
    cfg = sim_config()
    for spec, obj in sample:
        b = object_bounds(obj)
        assert np.allclose((b[0] + b[1]) / 2, 0, atol=1e-9), spec  # centred on the bounding box
        assert 0.02 <= float(np.max(b[1] - b[0])) <= 0.25, (spec, b)
        assert 100.0 <= obj.density <= 2500.0 and 0.5 <= obj.friction <= 1.0, spec
        assert mass_properties(obj, cfg)["density_mass"] > 0, spec
        cap = CATEGORY_MAX_GEOMS if spec.family in categories() else fam.MAX_GEOMS
        assert len(obj.primitives) <= cap, (spec, len(obj.primitives))


def test_sample_objects_build_simulator_models(sample):
    cfg = sim_config()
    for spec, obj in sample[::2]:
        validate_object(obj)
        assets, body = object_xml(obj, cfg)
        m = mujoco.MjModel.from_xml_string(scene_xml(cfg, assets, body))
        assert m.ngeom > len(obj.primitives)  # the hand's geoms plus the object's


def test_union_family_objects_are_connected():
    for seed in range(12):
        mesh = to_trimesh(fam.make_family_object("union", seed))
        assert mesh.metadata["union"] and len(mesh.split(only_watertight=False)) == 1, seed


@pytest.mark.parametrize("family", ["ring", "holed_plate", "vessel"])
def test_hollow_families_are_open_where_their_hole_is(family):
    for seed in range(6):
        obj = fam.make_family_object(family, seed)
        sdf, b = ObjectSDF(obj), object_bounds(obj)
        if family == "vessel":  # inside the cup, on its axis (the base disk's centre; a handle shifts the box)
            base = next(p for p in obj.primitives if p.part == "base")
            x = np.array([[base.pos[0], base.pos[1], b[0, 2] + 0.6 * (b[1, 2] - b[0, 2])]])
        else:  # the hole's middle; holed plates may have it off-centre: scan a small disk
            r = 0.1 * float(np.min(b[1, :2] - b[0, :2]))
            x = np.array([[0.0, 0.0, 0.0]]) if family == "ring" else \
                np.array([[u, v, 0.0] for u in np.linspace(-r, r, 5) for v in np.linspace(-r, r, 5)])
        assert (sdf(x) > 0).any(), (family, seed)


def test_fan_pieces_are_convex_and_tile_the_polygon():
    def area(p):
        return 0.5 * abs(np.dot(p[:, 0], np.roll(p[:, 1], -1)) - np.dot(p[:, 1], np.roll(p[:, 0], -1)))

    for seed in range(20):
        poly = fam.star_polygon(np.random.default_rng(seed), 5 + seed % 8, 0.05)
        pieces = fam.fan_convex_pieces(poly)
        assert all(fam._convex_ccw(p) for p in pieces)
        assert abs(sum(area(p) for p in pieces) - area(poly)) < 1e-12
        assert len(pieces) <= len(poly)


def test_widening_is_an_exact_transform_of_the_procedural_instance():
    base = make_object("stapler", 2_000_004)
    same = world.widen(base, np.random.default_rng(0), world.default_config(scale_range=(1.0, 1.0), anisotropy=0.0))
    assert dataclasses.replace(same, density=base.density, friction=base.friction) == base
    spec = world.ObjectSpec("stapler/2000004", "stapler", "test", 2_000_004)
    wide = world.make(spec)
    assert [p.part for p in wide.primitives] == [p.part for p in base.primitives]
    # boxes-only objects are stretched per axis: one linear map takes the base onto the widened object
    f = (object_bounds(wide)[1] - object_bounds(wide)[0]) / (object_bounds(base)[1] - object_bounds(base)[0])
    assert np.ptp(f) > 1e-3
    x = np.random.default_rng(1).uniform(*object_bounds(base), size=(4000, 3))
    np.testing.assert_array_equal(ObjectSDF(base)(x) < 0, ObjectSDF(wide)(x * f) < 0)
    with pytest.raises(ValueError, match="per-axis"):
        scale_primitive(Primitive("sphere", (0.01,)), (1.0, 2.0, 1.0))


def test_one_blob_is_decomposed_into_a_valid_object(tmp_path):
    spec = world.object_specs("train", world.default_config(family_counts=(("blob", 1, 0, 0),)))
    spec = [s for s in spec if s.family == "blob"][0]
    obj = world.make(spec, world.default_config(cache_dir=str(tmp_path)))
    validate_object(obj)
    assert all(p.kind == "convex" for p in obj.primitives) and 1 <= len(obj.primitives) <= fam.MAX_GEOMS
    assert 0.02 <= float(np.max(np.ptp(object_bounds(obj), 0))) <= 0.25
    assert obj.name == "blob/0000000" and mass_properties(obj, sim_config())["density_mass"] > 0
    again = world.make(spec, world.default_config(cache_dir=str(tmp_path)))  # read from the cache
    assert all(np.array_equal(a.vertices, b.vertices) for a, b in zip(obj.primitives, again.primitives))


def test_bad_inputs():
    with pytest.raises(ValueError, match="split"):
        world.object_specs("holdout")
    with pytest.raises(ValueError, match="unknown family"):
        world.default_config(val_families=("spaceship",))
    with pytest.raises(ValueError, match="overlap"):
        world.default_config(val_families=("ring",), test_families=("ring",))
    with pytest.raises(ValueError, match="held out"):
        world.default_config(val_families=("union", "ring"))
    with pytest.raises(ValueError, match="does not match"):
        world.make(world.ObjectSpec("mug/0000001", "mug", "train", 2))
    with pytest.raises(ValueError, match="unknown family"):
        world.make(world.ObjectSpec("spaceship/0000001", "spaceship", "train", 1))
    with pytest.raises(ValueError, match="mesh-based"):
        fam.make_family_object("blob", 0)
    assert isinstance(fam.make_family_object("polytope", 0), CompoundObject)
