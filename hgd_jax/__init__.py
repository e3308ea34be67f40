"""hgd-jax: pure-JAX HGDiffuser (human-guided SE(3) grasp diffusion).

Public entry point: :func:`hgd_jax.sample` (see :mod:`hgd_jax.api`).  ``sample``,
``SampleConfig``, ``SampleResult``, ``load_pretrained``, ``Knobs``, ``default_knobs``, ``make_sample_fn`` and the
sub-packages ``hand`` and ``baselines`` are imported lazily, so ``import hgd_jax`` stays light.
"""
from hgd_jax import se3, gripper  # noqa: F401

__version__ = "0.1.0"

_API_NAMES = ("sample", "SampleConfig", "SampleResult", "Knobs", "default_knobs", "make_sample_fn")
_SUBPACKAGES = ("api", "hand", "baselines")


def __getattr__(name):
    import importlib
    if name in _API_NAMES:
        return getattr(importlib.import_module("hgd_jax.api"), name)
    if name in ("load_pretrained", "pretrained_path"):
        return getattr(importlib.import_module("hgd_jax.train.pretrained"), name)
    if name in _SUBPACKAGES:
        return importlib.import_module(f"hgd_jax.{name}")
    raise AttributeError(f"module 'hgd_jax' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_API_NAMES) + list(_SUBPACKAGES) + ["load_pretrained", "pretrained_path"])
