"""A damaged dataset shard is never accepted: make_dataset rebuilds a truncated shard, with
--verify (hash) and without (the manifest's recorded size and the zip directory, cheap), and
loading one raises FileFormatError naming it."""
import os

import pytest

from experiments import make_dataset
from hgd_jax import files
from hgd_jax.data import dataset

ARGS = ["--labeller", "geometric", "--categories", "mug,knife", "--objects-per-category", "1",
        "--grasps-per-object", "8", "--cloud-points", "64"]


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "grasps"
    m = make_dataset.run(make_dataset.parse_args(["--out", str(out), *ARGS]))
    return out, m


def _truncate(path, keep: float = 0.6) -> None:
    data = path.read_bytes()
    path.write_bytes(data[:int(len(data) * keep)])


@pytest.mark.parametrize("verify", [True, False])
def test_a_truncated_shard_is_rebuilt(built, tmp_path, verify):
    src, first = built
    out = tmp_path / "grasps"
    os.makedirs(out / "shards")
    for rel in ["manifest.json"] + [e["shard"] for e in first["objects"]]:
        (out / rel).write_bytes((src / rel).read_bytes())
    entry = first["objects"][0]
    shard = out / entry["shard"]
    assert entry["bytes"] == shard.stat().st_size
    _truncate(shard)
    with pytest.raises(files.FileFormatError, match=str(shard)):
        dataset.load_dataset(out)
    args = make_dataset.parse_args(["--out", str(out), *ARGS] + (["--verify"] if verify else []))
    m = make_dataset.run(args)
    assert m["content_hash"] == first["content_hash"]  # rebuilt to the same arrays
    assert shard.stat().st_size == entry["bytes"]
    assert len(dataset.load_dataset(out, verify=True)) == len(first["objects"])


def test_a_shard_cut_to_its_recorded_size_is_still_caught(built, tmp_path):
    # an entry without a recorded size (a manifest of an earlier format): the zip directory check
    src, first = built
    out = tmp_path / "grasps"
    os.makedirs(out / "shards")
    for rel in ["manifest.json"] + [e["shard"] for e in first["objects"]]:
        (out / rel).write_bytes((src / rel).read_bytes())
    w = dataset.DatasetWriter(out, first["config"])
    name = first["objects"][1]["name"]
    del w.entries[name]["bytes"]
    assert w.done(name)
    _truncate(out / w.entries[name]["shard"], 0.9)
    assert not w.done(name)
    assert not dataset.DatasetWriter(out, first["config"], verify=True).done(name)
