"""Which hand model to use: MANO where a MANO file is configured, else the built-in hand."""
from __future__ import annotations

import os

from hgd_jax.hand.builtin import builtin_hand
from hgd_jax.hand.mano import HandModel, load_mano, resolve_mano_path


def hand_model(path: str | os.PathLike | None = None, side: str = "right") -> HandModel:
    """The hand model to use: MANO from ``path`` or ``$HGD_MANO_PATH`` if configured,
    else the licence-free built-in hand (right hand only).  Its arrays are concrete even
    when called inside a ``jax.jit`` / ``vmap`` / ``grad`` trace (both builders run eagerly)."""
    p = resolve_mano_path(path, side)
    if p is not None:
        return load_mano(p, side)
    if side != "right":
        raise ValueError("the built-in hand is a right hand; configure a MANO_LEFT.pkl for left hands")
    return builtin_hand()
