"""Procedural object library: categories, sizes, determinism, parts, splits, meshes."""
import numpy as np
import pytest

from hgd_jax.objects import (CATEGORIES, ObjectSDF, categories, category_parts, make_object, object_bounds,
                             object_split, to_trimesh)
from hgd_jax.objects.procedural import split_of
from hgd_jax.shapes import PRIMITIVE_KINDS

CATS = categories()


def test_library_covers_oakink_style_categories():
    assert len(CATS) >= 20
    for c in ["mug", "cup", "bottle", "bowl", "can", "knife", "hammer", "screwdriver", "wrench", "toothbrush",
              "pen", "fryingpan", "teapot", "flashlight", "scissors", "wineglass", "phone", "stapler",
              "trigger_sprayer", "power_drill"]:
        assert c in CATEGORIES


@pytest.mark.parametrize("seed", [0, 1, 17, 1_000_003, 2_000_011])
@pytest.mark.parametrize("cat", CATS)
def test_every_category_builds_realistic_centred_objects(cat, seed):
    obj = make_object(cat, seed)
    assert obj.category == cat and obj.name.startswith(cat)
    assert obj.parts == category_parts(cat)  # every declared part label is present, no other
    assert obj.density == 150.0
    b = object_bounds(obj)
    ext = b[1] - b[0]
    assert 0.03 <= ext.max() <= 0.45, ext  # metres: hand-held everyday objects
    assert ext.min() >= 0.002, ext
    np.testing.assert_allclose((b[0] + b[1]) / 2, 0.0, atol=1e-12)  # OakInk: bounding-box centre at origin
    for p in obj.primitives:
        assert p.kind in PRIMITIVE_KINDS
        if p.kind == "convex":
            assert len(p.vertices) <= 64  # MJX hulls must stay small
    # something fits the 0.08 m hand: the thinnest primitive is narrower than the opening
    widths = []
    for p in obj.primitives:
        if p.kind == "box":
            widths.append(2 * min(p.size))
        elif p.kind in ("sphere", "capsule"):
            widths.append(2 * p.size[0])
        else:
            v = np.asarray(p.vertices)
            widths.append((v.max(0) - v.min(0)).min())
    assert min(widths) < 0.075


@pytest.mark.parametrize("cat", CATS)
def test_same_seed_same_object_other_seed_other_object(cat):
    a, b, c = make_object(cat, 5), make_object(cat, 5), make_object(cat, 6)
    assert a == b
    for pa, pb in zip(a.primitives, b.primitives):
        if pa.kind == "convex":
            np.testing.assert_array_equal(pa.vertices, pb.vertices)
    assert object_bounds(a).tolist() != object_bounds(c).tolist()


def test_realistic_masses():
    for cat in CATS:
        m = to_trimesh(make_object(cat, 0))
        mass = m.volume * 150.0  # primitives overlap a little: an upper bound of the solid's mass
        assert 0.0005 < mass < 1.5, (cat, mass)


def test_unknown_category_and_bad_seed():
    with pytest.raises(ValueError, match="unknown category"):
        make_object("spaceship", 0)
    with pytest.raises(ValueError):
        make_object("mug", -1)
    with pytest.raises(ValueError, match="unknown category"):
        object_split("train", 2, ["mug", "spaceship"])
    with pytest.raises(ValueError, match="split"):
        object_split("holdout", 2)


def test_splits_are_disjoint_deterministic_and_by_instance():
    tr, va, te = (object_split(s, 12) for s in ("train", "val", "test"))
    assert len(tr) == len(va) == len(te) == 12 * len(CATS)
    assert not (set(tr) & set(va)) and not (set(tr) & set(te)) and not (set(va) & set(te))
    assert object_split("test", 12) == te
    assert object_split("train", 5) == [x for x in tr if x[1] < 5]  # growing a split keeps its instances
    assert {split_of(s) for _, s in tr} == {"train"} and {split_of(s) for _, s in te} == {"test"}
    names = {make_object(c, s).name for c, s in tr[:40] + te[:40]}
    assert len(names) == 80


@pytest.mark.parametrize("cat", ["mug", "teapot", "scissors", "bowl", "power_drill"])
def test_trimesh_has_per_face_part_labels(cat):
    obj = make_object(cat, 2)
    m = to_trimesh(obj)
    fp = m.metadata["face_parts"]
    assert fp.shape == (len(m.faces),) and m.metadata["part_names"] == obj.parts
    assert set(np.unique(fp)) == set(range(len(obj.parts)))
    np.testing.assert_allclose(m.bounds, object_bounds(obj), atol=1.5e-3)
    # each face's centroid lies on the surface of a primitive carrying the face's label
    sdf = ObjectSDF(obj)
    per = sdf.per_primitive(m.triangles_center)
    for k, name in enumerate(obj.parts):
        cols = [i for i, p in enumerate(obj.primitives) if p.part == name]
        d = np.abs(per[fp == k][:, cols]).min(-1)
        assert d.max() < 2e-3, (name, d.max())  # tessellated spheres/capsules sit within ~1 mm


def test_quaternion_helpers_follow_the_wxyz_convention():
    """geometry's quaternions are scalar-first (MuJoCo): checked against Rodrigues' formula."""
    from hgd_jax.objects.geometry import quat_axis_angle, quat_multiply, quat_to_matrix, quat_z_to
    axis, ang = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5]), 2.3
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rodrigues = np.eye(3) + np.sin(ang) * k + (1 - np.cos(ang)) * k @ k
    q = quat_axis_angle(3 * axis, ang)
    np.testing.assert_allclose(q[0], np.cos(ang / 2), atol=1e-15)
    np.testing.assert_allclose(quat_to_matrix(q), rodrigues, atol=1e-14)
    np.testing.assert_allclose(quat_to_matrix(2 * np.asarray(q)), rodrigues, atol=1e-14)  # normalised
    q2 = quat_axis_angle([0.0, 0.0, 1.0], 0.7)
    np.testing.assert_allclose(quat_to_matrix(quat_multiply(q, q2)), rodrigues @ quat_to_matrix(q2), atol=1e-14)
    for d in ([0.3, -0.4, 0.2], [0.0, 0.0, 2.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]):
        z = quat_to_matrix(quat_z_to(d))[:, 2]
        np.testing.assert_allclose(z, np.asarray(d) / np.linalg.norm(d), atol=1e-14)


@pytest.mark.parametrize("category,index,quat", [
    ("scissors", 0, (0.7064133590310772, 0.706413359031077, -0.031307605823993355, -0.03130760582399336)),
    ("scissors", 2, (0.7071067811865476, -0.5720614028176843, -0.41562693777745346, 0.0)),
    ("power_drill", 2, (0.9950041652780258, 0.0, 0.09983341664682815, 0.0)),
])
def test_procedural_orientations_are_pinned(category, index, quat):
    """Primitive orientations of seed-0 objects (composed and axis-angle quaternions) keep their values."""
    np.testing.assert_allclose(make_object(category, 0).primitives[index].quat, quat, rtol=0, atol=1e-12)
