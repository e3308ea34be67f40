"""Two-stage baseline ("Ours-TS"): unguided sampling, then selection by the constraint loss.

Stage 1 draws ``num_candidates`` grasps (paper: 100, 200, 500, 1000) from the same score
network *without* guidance; stage 2 keeps the ``num_keep`` candidates with the lowest
constraint loss ``beta * ReLU(|c(H) - P_region| - tau_region) + ReLU(d_sym - tau_direct)``
-- the same :func:`hgd_jax.diffusion.guidance.constraint_loss`, the same knobs and the same target
(P_region, D_direct) from the demonstration that guided sampling uses.  Same call style
and result type as :func:`hgd_jax.api.sample` (metres, object frame).
"""
from __future__ import annotations

import dataclasses

from hgd_jax import api


def two_stage(params, cloud, mano, *, key, num_candidates: int = 100, num_keep: int = 1,
              config: api.SampleConfig | None = None, knobs: api.Knobs | None = None,
              hand=None) -> api.SampleResult:
    """Ours-TS for one object and one demonstration -> :class:`hgd_jax.api.SampleResult`
    with the ``num_keep`` lowest-loss of ``num_candidates`` unguided grasps, lowest first.

    ``config`` as for :func:`hgd_jax.api.sample`; its ``guided`` and ``select`` are
    overridden (always unguided, always sorted).  Its ``init`` is kept (default "prior",
    the baseline of the paper).  ``result.index`` gives each kept grasp's candidate index.
    """
    config = api.SampleConfig() if config is None else config
    if not isinstance(config, api.SampleConfig):
        raise ValueError(f"config must be a SampleConfig, got {type(config).__name__}")
    if int(num_candidates) < 1:
        raise ValueError(f"num_candidates must be >= 1, got {num_candidates}")
    if not 1 <= int(num_keep) <= int(num_candidates):
        raise ValueError(f"num_keep must be in [1, num_candidates={num_candidates}], got {num_keep}")
    config = dataclasses.replace(config, guided=False, select="best")
    return api.sample(params, cloud, mano, key=key, num_grasps=int(num_candidates), num_keep=int(num_keep),
                      config=config, knobs=knobs, hand=hand)
