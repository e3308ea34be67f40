"""Demonstration generator, task table, differentiable SDF and the OakInk-layout demo sets."""
import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from hgd_jax.demos import TASK_PARTS, TASKS, DemoConfig, generate_demo, read_demo_set, task_part, write_demo_set
from hgd_jax.demos import sdf as sdf_lib
from hgd_jax.hand import mano as mano_lib
from hgd_jax.hand.builtin import builtin_hand
from hgd_jax.hand.oakink import load_hand_param
from hgd_jax.hand.targets import demo_to_target
from hgd_jax.objects import ObjectSDF, categories, category_parts, make_object
from hgd_jax.objects.pointcloud import sample_surface

CASES = [("knife", "use"), ("knife", "handover"), ("mug", "hold"), ("bottle", "use"), ("hammer", "handover")]
CFG = DemoConfig(steps=80)


@pytest.fixture(scope="module")
def hand():
    return builtin_hand()


@pytest.fixture(scope="module")
def demos(hand):
    out = {}
    for c, t in CASES:
        obj = make_object(c, 2_000_000)
        out[(c, t)] = (obj, generate_demo(obj, t, 0, model=hand, config=CFG))
    return out


def test_task_table_covers_every_category_with_real_parts():
    assert set(TASK_PARTS) == set(categories())
    for c in categories():
        for t in TASKS:
            assert task_part(c, t).part in category_parts(c)
    assert task_part("knife", "use").part == "handle" and task_part("knife", "handover").part == "blade"
    assert task_part("mug", "use").part == "handle" and task_part("mug", "hold").part == "body"
    with pytest.raises(ValueError):
        task_part("knife", "throw")


@pytest.mark.parametrize("cat", ["mug", "knife", "bowl", "teapot"])
def test_jax_sdf_matches_numpy_sdf(cat):
    obj = make_object(cat, 2_000_001)
    x = np.random.default_rng(0).normal(size=(400, 3)) * 0.06
    got = np.asarray(sdf_lib.sdf_jit(sdf_lib.pack_object(obj), jnp.asarray(x, jnp.float32)))
    np.testing.assert_allclose(got, ObjectSDF(obj)(x), atol=2e-6)


def test_p_region_lies_on_the_demonstrated_part(demos, hand):
    """Independent check: P_region from demo_to_target on a fresh cloud, nearest point's label."""
    on = []
    for (c, t), (obj, d) in demos.items():
        cloud = sample_surface(obj, 1024, seed=123)
        mano = mano_lib.ManoParams(*(jnp.asarray(x) for x in d.params))
        tgt = demo_to_target(mano, jnp.asarray(cloud.points), model=hand)
        near = np.argmin(np.linalg.norm(cloud.points - np.asarray(tgt.point), axis=-1))
        on.append(cloud.part_names[cloud.parts[near]] == task_part(c, t).part)
        # the palm faces the part: the hand's palm normal points at the object, not away from it
        out = mano_lib.forward(hand, mano)
        to_obj = np.asarray(tgt.point) - np.asarray(out.palm_centre)
        assert float(np.dot(np.asarray(out.palm_normal), to_obj)) > 0, (c, t)
    assert np.mean(on) >= 0.8, on


def test_fingers_close_onto_the_surface_without_deep_penetration(demos, hand):
    near = {}
    for (c, t), (obj, d) in demos.items():
        out = mano_lib.forward(hand, mano_lib.ManoParams(*(jnp.asarray(x) for x in d.params)))
        s = ObjectSDF(obj)(np.asarray(out.vertices, float))
        assert s.min() > -0.006, (c, t, s.min())  # at most a few millimetres, like OakInk hands
        tips = np.asarray(out.joints)[[4, 8, 12, 16, 20]]
        near[(c, t)] = int(np.sum(ObjectSDF(obj)(tips) < 0.02))
        assert near[(c, t)] >= 1, (c, t)  # a fingertip at the surface
        assert d.num_contacts > 0
        flex = np.asarray(d.params.pose[3:])
        assert np.linalg.norm(flex) > 0.3  # fingers are closed, not the flat hand
    # the hand really grasps: two or more fingertips within 2 cm of the surface on most demos
    # (the generator accepts a demo on P_region and penetration, not on fingertips: a thin
    # blade held in a pinch can leave all but the thumb's tip 2.0-2.4 cm away)
    assert np.mean([n >= 2 for n in near.values()]) >= 0.8, near


def test_same_seed_same_demo_other_seed_other_demo(demos, hand):
    obj, d = demos[("knife", "use")]
    again = generate_demo(obj, "use", 0, model=hand, config=CFG)
    for a, b in zip(d.params, again.params):
        np.testing.assert_array_equal(a, b)
    other = generate_demo(obj, "use", 1, model=hand, config=CFG)
    assert not np.allclose(d.params.shape, other.params.shape)


def test_demo_set_round_trip_through_the_oakink_reader(tmp_path, demos, hand):
    m = write_demo_set(tmp_path, "test", 1, 0, ["knife"], ["use", "handover"], model=hand, config=CFG,
                       progress=False)
    assert m["num_demos"] == 2 and m["version"] == 1
    recs = read_demo_set(tmp_path)
    assert [r.spec.task for r in recs] == ["use", "handover"]
    for r in recs:
        _, d = demos[("knife", r.spec.task)]
        p = load_hand_param(r.path)  # the OakInk reader itself
        np.testing.assert_allclose(np.asarray(p.pose), d.params.pose, atol=0)
        np.testing.assert_allclose(np.asarray(p.shape), d.params.shape, atol=0)
        np.testing.assert_allclose(np.asarray(p.trans), d.params.trans, atol=0)
        assert (tmp_path / r.spec.relpath / "source.txt").read_text().strip() == {"use": "0001",
                                                                                   "handover": "0004"}[r.spec.task]
    # same settings again: nothing regenerated, same digest; a changed file is detected
    assert write_demo_set(tmp_path, "test", 1, 0, ["knife"], ["use", "handover"], model=hand, config=CFG,
                          progress=False)["digest"] == m["digest"]
    pkl = tmp_path / recs[0].spec.relpath / "hand_param.pkl"
    pkl.write_bytes(pkl.read_bytes() + b"\x00")
    with pytest.raises(ValueError, match="does not match"):
        read_demo_set(tmp_path)


def test_config_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        CFG.steps = 3


def test_load_or_write_never_narrows_or_overwrites_a_set(tmp_path, hand):
    """A run asking for a subset reads it from the bigger set (the manifest stays whole); one
    asking for more extends the set; a set made with another config is refused, not rewritten."""
    from hgd_jax.demos import load_or_write
    from hgd_jax.demos.dataset import read_manifest
    m = write_demo_set(tmp_path, "test", 1, 0, ["knife"], ["use", "handover"], model=hand, config=CFG,
                       progress=False)
    sub = load_or_write(tmp_path, "test", 1, 0, ["knife"], ["handover"], model=hand, config=CFG, progress=False)
    assert [(r.spec.category, r.spec.task) for r in sub] == [("knife", "handover")]
    assert read_manifest(tmp_path)["digest"] == m["digest"]  # untouched
    more = load_or_write(tmp_path, "test", 1, 0, ["knife", "mug"], ["use"], model=hand, config=CFG, progress=False)
    assert [(r.spec.category, r.spec.task) for r in more] == [("knife", "use"), ("mug", "use")]
    grown = read_manifest(tmp_path)
    assert grown["num_demos"] == 4 and set(grown["categories"]) == {"knife", "mug"}  # union, knife reused
    knife_use = [e for e in grown["entries"] if e["category"] == "knife" and e["task"] == "use"][0]
    assert knife_use["sha256"] == [e for e in m["entries"] if e["task"] == "use"][0]["sha256"]
    with pytest.raises(ValueError, match="other settings"):
        load_or_write(tmp_path, "test", 1, 0, ["knife"], ["use"], model=hand,
                      config=dataclasses.replace(CFG, steps=81), progress=False)
    assert read_manifest(tmp_path)["digest"] == grown["digest"]
    # no config given: the set's own (CFG, not the default DemoConfig) is used, nothing regenerated
    again = load_or_write(tmp_path, "test", 1, 0, ["mug"], ["use"], model=hand, progress=False)
    assert again[0].meta["sha256"] == more[1].meta["sha256"]
    assert read_manifest(tmp_path)["digest"] == grown["digest"]


def test_make_demos_command_writes_the_set_it_is_asked_for(tmp_path, capsys):
    from experiments import make_demos
    from hgd_jax.demos.dataset import read_manifest
    m = make_demos.main(["--out", str(tmp_path), "--categories", "knife", "--tasks", "use", "--max-tries", "2"])
    assert m["num_demos"] == 1 and read_manifest(tmp_path)["config"]["max_tries"] == 2
    assert [(r.spec.category, r.spec.task, r.spec.seed) for r in read_demo_set(tmp_path)] == [("knife", "use", 0)]
    assert m["digest"][:12] in capsys.readouterr().out
