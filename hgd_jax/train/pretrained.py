"""Shipped pretrained score networks (trained by ``python -m experiments.train --config paper``).

Files live in ``hgd_jax/assets/`` as portable parameter files (see :mod:`hgd_jax.train.checkpoint`):

- ``"dit"`` (default): the paper-size DiT (depth 4, width 128, 30 gripper points, 1024-point
  clouds), trained 180 s (6.5k steps) on one H100; ``"mlp"``: the paper-size "w/o DiT"
  ablation, trained the same 180 s (15k steps).
- ``"dit-world"``: the paper-size DiT trained on the labelled shards of the world
  (:mod:`hgd_jax.objects.world`: procedural categories, shape families and package meshes),
  60k steps on 648 objects and 20k more on 1,088 (docs/training.md); it holds more of its
  grasps on real meshes than ``"dit"`` (docs/eval_meshes.md). Its record names the world's
  version and the sha256 of the labels' manifest.
- ``"dit-small"`` / ``"mlp-small"``: small models trained on the 2-core CPU (fast on a CPU,
  used by the ``--small`` smoke runs).

All were trained on this project's objects with simulator-labelled grasps, not on ACRONYM:
see docs/results.md for how well they do and on what.
"""
from __future__ import annotations

import os

from hgd_jax.train import checkpoint

ASSETS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "assets")
FILES = {"dit": "hgd_dit.npz", "mlp": "hgd_mlp.npz", "dit-world": "hgd_dit_world.npz",
         "dit-small": "hgd_dit_small.npz", "mlp-small": "hgd_mlp_small.npz"}


def pretrained_path(backbone: str = "dit") -> str:
    if backbone not in FILES:
        raise ValueError(f"backbone must be one of {sorted(FILES)}, got {backbone!r}")
    return os.path.join(ASSETS, FILES[backbone])


def load_pretrained(backbone: str = "dit"):
    """-> (params, ModelConfig, meta) of the shipped checkpoint for ``backbone``.  ``meta``: the
    training run's record (step, ema, sizes, data_hash, ...) with ``world_version`` (the version
    of ``hgd_jax.objects.world`` its labels were made from) and ``data_manifest_sha256`` (sha256
    of its data's ``manifest.json``), None where the file does not record them."""
    path = pretrained_path(backbone)
    if not os.path.exists(path):
        raise FileNotFoundError(
            f"no shipped checkpoint at {path}; train one with `python -m experiments.train --config paper "
            f"--backbone {backbone.split('-')[0]}` and pass its params.npz instead")
    params, cfg, meta = checkpoint.load_params(path)
    return params, cfg, {**dict.fromkeys(checkpoint.PROVENANCE_KEYS), **meta}
