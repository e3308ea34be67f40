"""``experiments.eval_sampler --meshes``: a folder of meshes the test writes (a box, a torus, a cup
made with trimesh) evaluated on the CPU, resumed, and its bad inputs refused clearly."""
import json
import os

import numpy as np
import pytest
import trimesh

from experiments import eval_sampler

BOX = (0.03, 0.04, 0.06)  # m


def _cup(sections: int = 10) -> trimesh.Trimesh:
    """A 7 cm wide, 9 cm tall cup with 5 mm walls and a 5 mm floor (watertight)."""
    outer = trimesh.creation.cylinder(0.035, 0.09, sections=sections)
    inner = trimesh.creation.cylinder(0.03, 0.09, sections=sections)
    inner.apply_translation((0.0, 0.0, 0.005))
    return outer.difference(inner)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    d = tmp_path_factory.mktemp("meshes")
    trimesh.creation.box(BOX).export(d / "box.stl")
    trimesh.creation.torus(0.04, 0.012, major_sections=12, minor_sections=6).export(d / "torus.obj")
    _cup().export(d / "cup.ply")
    return d


def _argv(folder, tmp, *extra):
    return ["--meshes", str(folder), "--small", "--grasps", "8", "--labeller", "mujoco", "--out",
            str(tmp / "res.json"), "--work-dir", str(tmp / "work"), "--cache-dir", str(tmp / "decomp"), *extra]


@pytest.fixture(scope="module")
def run(folder, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("out")
    assert eval_sampler.main(_argv(folder, tmp)) == 0
    return tmp, json.loads((tmp / "res.json").read_text())


def test_a_folder_of_meshes_runs_on_the_cpu_and_the_box_is_grasped(run):
    tmp, res = run
    assert res["labeller"] == "mujoco" and res["mode"] == "meshes"
    rows = {r["object"]: r for r in res["objects"]}
    assert list(rows) == ["box.stl", "cup.ply", "torus.obj"]  # every mesh file, sorted by name
    for r in rows.values():
        assert r["grasps"] == 8 and sum(r["outcome_counts"].values()) == 8
        assert abs(sum(r["outcome_pct"].values()) - 100.0) < 1e-9
        assert 1 <= r["hulls"] <= 16
    box = rows["box.stl"]
    assert box["outcome_counts"]["success"] > 0, box
    np.testing.assert_allclose(sorted(box["extents_m"]), sorted(BOX), atol=1e-9)  # metres, as written
    assert box["hulls"] == 1  # a closed convex mesh is its own hull (STL corners merged)
    s = res["summary"]
    assert s["objects"] == 3 and s["grasps"] == 24
    assert s["success_pct"] == pytest.approx(100 * sum(r["outcome_counts"]["success"] for r in rows.values()) / 24)
    md = (tmp / "res.md").read_text()
    for name in rows:
        assert f"| {name} |" in md
    assert "**Summary**: 3 objects x 8 grasps" in md
    png = (tmp / "res.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_a_rerun_skips_finished_objects_and_writes_the_same_table(run, folder, monkeypatch):
    tmp, res = run

    def fail(*a, **k):
        raise AssertionError("a finished object was evaluated again")

    monkeypatch.setattr(eval_sampler, "evaluate_object", fail)
    assert eval_sampler.main(_argv(folder, tmp)) == 0
    again = json.loads((tmp / "res.json").read_text())
    assert again["objects"] == res["objects"] and again["summary"] == res["summary"]
    assert len(os.listdir(tmp / "work")) == 1 and len(os.listdir(next((tmp / "work").iterdir()))) == 3


def test_empty_and_meshless_folders_are_refused(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit, match="no mesh files .*it is empty"):
        eval_sampler.main(["--meshes", str(tmp_path / "empty")])
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "readme.txt").write_text("x")
    with pytest.raises(SystemExit, match="holds 1 other entries .*readme.txt"):
        eval_sampler.main(["--meshes", str(tmp_path / "notes")])
    with pytest.raises(SystemExit, match="no such folder"):
        eval_sampler.main(["--meshes", str(tmp_path / "missing")])


def test_unreadable_and_wrongly_sized_files_are_named_and_skipped_or_fatal_with_strict(tmp_path, capsys):
    d = tmp_path / "m"
    d.mkdir()
    trimesh.creation.box((30.0, 40.0, 60.0)).export(d / "box_mm.stl")  # millimetres, read as metres
    trimesh.creation.box((0.003, 0.004, 0.005)).export(d / "bead.stl")
    (d / "broken.obj").write_text("not a mesh\n")
    items, problems = eval_sampler.folder_items(d)
    assert items == [] and [n for n, _ in problems] == ["bead.stl", "box_mm.stl", "broken.obj"]
    why = dict(problems)
    assert "5.00 mm long" in why["bead.stl"] and "too small" in why["bead.stl"]
    assert "60.00 m long" in why["box_mm.stl"] and "--units mm" in why["box_mm.stl"]
    assert "broken.obj" in why["broken.obj"]
    items, problems = eval_sampler.folder_items(d, units="mm")  # the millimetre box fits, the others do not
    assert [i.key for i in items] == ["box_mm.stl"] and np.isclose(items[0].info["longest_m"], 0.06)
    assert items[0].info["scale"] == 0.001
    assert eval_sampler.main(["--meshes", str(d), "--strict", "--out", str(tmp_path / "r.json")]) == 2
    err = capsys.readouterr().err
    assert all(n in err for n in ("bead.stl", "box_mm.stl", "broken.obj")) and not (tmp_path / "r.json").exists()
    with pytest.raises(SystemExit, match="no usable mesh"):
        eval_sampler.main(["--meshes", str(d), "--out", str(tmp_path / "r.json")])


def test_mesh_flags_need_a_mesh_mode_and_units_exclude_real_val():
    for argv in (["--units", "mm"], ["--max-objects", "2"], ["--strict"], ["--real-val", "--units", "cm"],
                 ["--meshes", "x", "--real-val"], ["--meshes", "x", "--scale", "0"]):
        with pytest.raises(SystemExit):
            eval_sampler.parse_args(argv)
    a = eval_sampler.parse_args([])  # the split mode keeps its defaults
    assert a.out == "experiments/results/eval_sampler.json" and a.points == 1024
    assert eval_sampler.parse_args(["--real-val"]).out == "experiments/results/eval_meshes.json"


def test_collision_gamma_guides_by_the_cloud_alone_and_is_validated():
    import jax
    import jax.numpy as jnp

    from hgd_jax import se3
    from hgd_jax.diffusion import guidance
    from hgd_jax.diffusion import langevin as sampler_lib
    from hgd_jax.nn import score_network as model_lib
    for bad in ("-1", "nan", "inf"):
        with pytest.raises(SystemExit):
            eval_sampler.parse_args(["--collision-gamma", bad])
    cfg, sc = model_lib.small_config(), sampler_lib.SamplerConfig(num_levels=2, steps_per_level=1, refine_steps=1)
    _, _, gk0, _ = eval_sampler.unguided_sampler(cfg, sc, 4)
    assert float(gk0.gamma) == 0.0  # the paper's unguided sampler: no term at all
    _, _, gk, tgt = eval_sampler.unguided_sampler(cfg, sc, 4, collision_gamma=30.0)
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(0), 3)
    q = jax.random.normal(k1, (64, 4))
    rot = se3.quat_to_matrix(q / jnp.linalg.norm(q, axis=-1, keepdims=True))  # any orientation, near the cloud
    trans = 0.05 * jax.random.normal(k2, (64, 3))
    cloud = 0.03 * jax.random.normal(k3, (256, 3))
    loss = guidance.guidance_loss(rot, trans, tgt, cloud, gk, collision=True)
    pen = guidance.penetration(rot, trans, cloud)
    assert float(jnp.max(pen)) > 0  # some of these hands hold cloud points
    np.testing.assert_allclose(np.asarray(loss), 30.0 * np.asarray(pen), rtol=1e-6, atol=1e-9)


def test_the_split_mode_evaluates_only_the_named_backbones(tmp_path):
    with pytest.raises(SystemExit):
        eval_sampler.parse_args(["--backbones", "cnn"])
    with pytest.raises(SystemExit):
        eval_sampler.parse_args(["--backbones", ","])
    out = tmp_path / "res.json"
    assert eval_sampler.main(["--small", "--backbones", "dit", "--labeller", "mujoco", "--out", str(out)]) == 0
    assert "NaN" not in out.read_text()  # strict JSON, also where no object has two successes to compare
    res = json.loads(out.read_text())
    assert list(res["backbones"]) == ["dit"] and len(res["objects"]) == 2  # the --small split: mug, knife
    b = res["backbones"]["dit"]
    assert abs(sum(b["outcome_pct"].values()) - 100.0) < 1e-6 and 0 <= b["success_pct"] <= 100


def test_antipodal_starts_are_checked_as_they_are_at_t_max_0_and_refined_otherwise(folder, tmp_path):
    for argv in (["--t-max", "0.5"], ["--init", "antipodal"], ["--real-val", "--init", "antipodal", "--t-max", "2"]):
        with pytest.raises(SystemExit):
            eval_sampler.parse_args(argv)  # --t-max needs --init antipodal, --init a mesh mode, t_max in [0, 1]
    box = tmp_path / "box"
    box.mkdir()
    (box / "box.stl").write_bytes((folder / "box.stl").read_bytes())
    out = {}
    for t_max in ("0", "0.05"):
        tmp = tmp_path / t_max
        assert eval_sampler.main(_argv(box, tmp, "--init", "antipodal", "--t-max", t_max)) == 0
        res = json.loads((tmp / "res.json").read_text())
        assert res["settings"]["init"] == "antipodal" and res["settings"]["t_max"] == float(t_max)
        rec = json.loads(next((tmp / "work").rglob("*.json")).read_text())
        out[t_max] = np.asarray(rec["poses"])
    item = eval_sampler.folder_items(box, cache_dir=str(tmp_path / "0" / "decomp"))[0][0]
    starts = eval_sampler.antipodal_starts(item.make(), 8, 0, item.key)
    np.testing.assert_allclose(out["0"], starts, atol=1e-6)  # t_max 0: the candidates themselves are checked
    moved = np.linalg.norm(out["0.05"][:, :3, 3] - starts[:, :3, 3], axis=-1)
    assert moved.max() > 1e-3 and moved.max() < 0.25  # refined from their starts, not drawn from the prior


def test_candidates_keep_the_grasps_clearest_of_the_cloud(folder, tmp_path):
    """--candidates K: the checked grasps are the --grasps of K sampled ones with the lowest
    clearance score, clearest first; the flag is validated and goes into the settings."""
    import jax.numpy as jnp

    from hgd_jax import selection
    for argv in (["--candidates", "8"], ["--real-val", "--grasps", "8", "--candidates", "4"],
                 ["--real-val", "--candidates", "64", "--init", "antipodal"]):
        with pytest.raises(SystemExit):
            eval_sampler.parse_args(argv)  # needs a mesh mode, K >= --grasps, the prior
    box = tmp_path / "box"
    box.mkdir()
    (box / "box.stl").write_bytes((folder / "box.stl").read_bytes())
    tmp = tmp_path / "run"
    assert eval_sampler.main(_argv(box, tmp, "--grasps", "4", "--candidates", "12")) == 0
    res = json.loads((tmp / "res.json").read_text())
    assert res["settings"]["candidates"] == 12 and res["objects"][0]["grasps"] == 4
    assert "the clearest of 12 sampled" in (tmp / "res.md").read_text()
    # keep_clearest itself: the kept poses are the lowest scores, in order
    rng = np.random.default_rng(0)
    cloud = jnp.asarray(rng.uniform(-0.02, 0.02, (300, 3)), jnp.float32)
    poses = np.tile(np.eye(4), (10, 1, 1))
    poses[:, :3, 3] = rng.uniform(-0.12, 0.02, (10, 3)) - np.array([0.0, 0.0, 0.08])  # some in, some off the cloud
    poses = jnp.asarray(poses, jnp.float32)
    kn = selection.default_knobs()
    pen, empty = selection.clearance_terms(poses, cloud, kn.contact_margin)
    score = np.asarray(kn.clear_weight * pen + kn.empty_weight * empty)
    kept = np.asarray(eval_sampler.keep_clearest(poses, cloud, 3))
    np.testing.assert_allclose(kept, np.asarray(poses)[np.argsort(score, kind="stable")[:3]])
    assert len(set(np.round(score, 6))) > 1  # the scores differ, so the order is a real choice


def test_centre_distance_is_the_grasp_centres_signed_distance_to_the_object(run):
    from hgd_jax import gripper
    from hgd_jax.shapes import CompoundObject, Primitive
    box = CompoundObject("box", "test", (Primitive("box", (0.02, 0.02, 0.02)),))
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 2, 3] = -gripper.GRASP_CENTER[2]  # grasp centre at the origin, 2 cm inside every face
    poses[1, 0, 3], poses[2, 1, 3] = 0.07, -0.03  # 5 cm and 1 cm outside
    np.testing.assert_allclose(eval_sampler.centre_distance(poses, box), [-0.02, 0.05, 0.01], atol=1e-9)
    _, res = run
    for r in res["objects"]:
        assert 0.0 <= r["outside_pct"] <= 100.0
    s = res["summary"]
    assert s["outside_pct"] == pytest.approx(sum(r["outside_pct"] * r["grasps"] for r in res["objects"]) / s["grasps"])


def test_world_split_mode_evaluates_every_nth_world_object(tmp_path):
    """--world-split S --world-stride N: every N-th object of the world's split, built as the
    world builds it, named by its object id; the flags are validated."""
    from hgd_jax.objects import world
    for argv in (["--world-stride", "2"], ["--world-split", "val", "--world-stride", "0"],
                 ["--world-split", "val", "--real-val"], ["--world-split", "val", "--units", "mm"]):
        with pytest.raises(SystemExit):
            eval_sampler.parse_args(argv)
    with pytest.raises(ValueError, match="real-val"):
        eval_sampler.world_items("real_val")
    out = tmp_path / "res.json"
    argv = ["--world-split", "val_families", "--world-stride", "50", "--max-objects", "2", "--small", "--grasps", "2",
            "--labeller", "mujoco", "--out", str(out), "--work-dir", str(tmp_path / "work"),
            "--cache-dir", str(tmp_path / "decomp")]
    assert eval_sampler.main(argv) == 0
    res = json.loads(out.read_text())
    want = [s.object_id for s in world.object_specs("val_families")[::50][:2]]
    assert res["mode"] == "world" and [r["object"] for r in res["objects"]] == want
    assert res["settings"]["world_split"] == "val_families" and res["settings"]["world_stride"] == 50
    assert "the training world's split `val_families`" in (tmp_path / "res.md").read_text()
