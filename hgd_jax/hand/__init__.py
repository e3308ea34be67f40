"""Human-hand side of HGDiffuser: MANO layer, built-in hand, OakInk I/O, contacts, targets."""
from hgd_jax.hand.mano import (  # noqa: F401
    HandModel, HandOutput, ManoParams, forward, hand_model, load_mano, mano_params,
    pca_to_pose, resolve_mano_path,
)
from hgd_jax.hand.builtin import builtin_hand  # noqa: F401
