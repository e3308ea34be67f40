"""Portable parameter files: one ``.npz`` (numpy-readable) with a config record.

Layout of a parameter file (format version 1):
- one array per leaf, named by its path in the params dict joined with '/'
  (e.g. ``params/blocks/b0/attn/qkv/w``);
- ``__format__``: the string ``"hgd-jax-params"``; ``__version__``: int format version;
- ``__config__``: JSON of the :class:`ModelConfig` (and anything in ``meta``; files exported
  by training record ``step``, ``ema``, ``sizes``, ``data_hash``, ``world_version`` (the
  version of ``hgd_jax.objects.world`` the training labels were made from) and
  ``data_manifest_sha256`` (sha256 of the training data's ``manifest.json``), see
  :func:`hgd_jax.train.loop.data_provenance`).

Writes are atomic (temp file in the same folder, then ``os.replace``), so a crash never
leaves a half-written file under the final name.
"""
from __future__ import annotations

import io
import json
import os

import jax
import numpy as np

from hgd_jax.nn import score_network as model_lib
from hgd_jax import files
from hgd_jax.atomic import atomic_write_bytes

FORMAT_NAME = "hgd-jax-params"
FORMAT_VERSION = 1


def _named_leaves(tree, prefix: str) -> list[tuple[str, object]]:
    out = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        keys = [str(getattr(k, "key", getattr(k, "idx", getattr(k, "name", k)))) for k in path]
        out.append(("/".join([prefix, *keys]), leaf))
    return out


def flatten(tree, prefix: str) -> dict[str, np.ndarray]:
    """Nested dicts of arrays -> {'prefix/a/b': array}."""
    return {k: np.asarray(v) for k, v in _named_leaves(tree, prefix)}


def unflatten_like(template, arrays: dict[str, np.ndarray], prefix: str, source: str = "file",
                   what: str = "hgd-jax file"):
    """Rebuild a pytree with ``template``'s structure from flat arrays.

    :class:`hgd_jax.files.FileFormatError` (naming ``source``) when the names or shapes differ
    from the template's, or a floating-point array holds NaN or inf."""
    flat_t = dict(_named_leaves(template, prefix))
    want, have = set(flat_t), {k for k in arrays if k.startswith(prefix + "/")}
    if want != have:
        missing, extra = sorted(want - have), sorted(have - want)
        raise files.FileFormatError(
            source, what, f"parameter structure does not match the model config: "
            f"{len(missing)} missing (e.g. {missing[:3]}), {len(extra)} unexpected (e.g. {extra[:3]})")
    for k, v in flat_t.items():
        if tuple(arrays[k].shape) != tuple(v.shape):
            raise files.FileFormatError(source, what, f"{k} has shape {arrays[k].shape}, the model expects {v.shape}")
        a = arrays[k]
        if np.issubdtype(a.dtype, np.floating) and not np.all(np.isfinite(a)):
            raise files.FileFormatError(source, what, f"{k} holds {int(np.sum(~np.isfinite(a)))} non-finite values")
    leaves = [arrays[k] for k in flat_t]  # same order as tree_flatten
    treedef = jax.tree_util.tree_structure(template)
    return jax.tree_util.tree_unflatten(treedef, [jax.numpy.asarray(x) for x in leaves])


def save_npz(path: str, arrays: dict[str, np.ndarray]) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def save_params(path: str, params, cfg: model_lib.ModelConfig, meta: dict | None = None) -> None:
    """Write params + config to one portable .npz file, atomically."""
    record = {"model": cfg.to_dict(), "meta": meta or {}}
    arrays = flatten(params, "params")
    arrays["__format__"] = np.array(FORMAT_NAME)
    arrays["__version__"] = np.array(FORMAT_VERSION)
    arrays["__config__"] = np.array(json.dumps(record))
    save_npz(path, arrays)


def read_npz(path: str, what: str = "hgd-jax parameter file") -> dict[str, np.ndarray]:
    """The arrays of ``path``: FileNotFoundError when missing, :class:`hgd_jax.files.FileFormatError`
    when damaged (truncated, random bytes, not an npz)."""
    return files.read_npz(path, what)


def read_record(arrays: dict, path: str, what: str, format_name: str, max_version: int) -> dict:
    """The JSON config record of a file of ``format_name``, its format and version checked."""
    if str(arrays.get("__format__", "")) != format_name:
        raise files.FileFormatError(path, what, f"no '__format__' = {format_name!r}")
    try:
        version = int(arrays["__version__"])
        record = json.loads(str(arrays["__config__"]))
    except (KeyError, TypeError, ValueError) as e:
        raise files.FileFormatError(path, what, f"bad header: {type(e).__name__}: {e}") from None
    if version > max_version:
        raise files.FileFormatError(path, what, f"format version {version}; this hgd-jax reads up to {max_version}")
    if not isinstance(record, dict):
        raise files.FileFormatError(path, what, "'__config__' is not a JSON object")
    return record


PROVENANCE_KEYS = ("world_version", "data_manifest_sha256")  # what training data a parameter file came from


def load_params(path: str):
    """Read a file written by :func:`save_params` -> (params, ModelConfig, meta)."""
    what = "hgd-jax parameter file"
    arrays = read_npz(path, what)
    record = read_record(arrays, path, what, FORMAT_NAME, FORMAT_VERSION)
    try:
        cfg = model_lib.ModelConfig.from_dict(record["model"])
    except (KeyError, TypeError, ValueError) as e:
        raise files.FileFormatError(path, what, f"bad model config: {type(e).__name__}: {e}") from None
    template = jax.eval_shape(lambda: model_lib.init(jax.random.PRNGKey(0), cfg))
    params = unflatten_like(template, arrays, "params", source=path, what=what)
    return params, cfg, record.get("meta", {})
