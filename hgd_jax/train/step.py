"""Pure training step for the score network (optax; state is a NamedTuple pytree).

``train_step(state, batch, key) -> (state, metrics)`` does one AdamW step on the DSM loss
and updates an exponential moving average of the parameters.  :func:`make_multi_step`
runs several steps in one call with ``lax.scan`` (one compiled call per chunk of steps);
jit it at the outermost boundary.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from hgd_jax.diffusion import score_matching as diffusion
from hgd_jax.nn import score_network as model_lib


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    learning_rate: float = 1e-4
    weight_decay: float = 1e-4
    grad_clip: float = 1.0  # global-norm clip (0: off)
    ema_decay: float = 0.999
    warmup_steps: int = 0
    # probability per batch object of a single-view partial cloud instead of the full one
    # (hgd_jax.perception.partial_views; drawn by hgd_jax.train.loop's batch samplers; 0: off)
    partial_views: float = 0.0

    def __post_init__(self):
        if not 0.0 <= self.partial_views <= 1.0:
            raise ValueError(f"partial_views must be a probability in [0, 1], got {self.partial_views}")


class TrainState(NamedTuple):
    params: dict
    ema_params: dict
    opt_state: optax.OptState
    step: jax.Array


def make_optimizer(cfg: TrainConfig = TrainConfig()) -> optax.GradientTransformation:
    """AdamW (lr 1e-4, weight decay 1e-4 by default), optional clip and warm-up, chained."""
    lr = cfg.learning_rate
    if cfg.warmup_steps:
        lr = optax.linear_schedule(0.0, cfg.learning_rate, cfg.warmup_steps)
    parts = [optax.clip_by_global_norm(cfg.grad_clip)] if cfg.grad_clip else []
    parts.append(optax.adamw(lr, weight_decay=cfg.weight_decay))
    return optax.chain(*parts)


def init_state(key: jax.Array, model_cfg: model_lib.ModelConfig, optimizer) -> TrainState:
    params = model_lib.init(key, model_cfg)
    ema = jax.tree_util.tree_map(jnp.copy, params)  # its own buffers (the step donates the state)
    return TrainState(params, ema, optimizer.init(params), jnp.zeros((), jnp.int32))


def make_train_step(model_cfg: model_lib.ModelConfig, optimizer, cfg: TrainConfig = TrainConfig()):
    """One optimisation step: ``(state, batch, key) -> (state, metrics)``."""

    def train_step(state: TrainState, batch: dict, key: jax.Array):
        (loss, metrics), grads = jax.value_and_grad(diffusion.dsm_loss, has_aux=True)(
            state.params, batch, key, model_cfg)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        ema = optax.incremental_update(params, state.ema_params, 1.0 - cfg.ema_decay)
        metrics = dict(metrics, grad_norm=optax.tree.norm(grads))
        return TrainState(params, ema, opt_state, state.step + 1), metrics

    return train_step


def make_multi_step(train_step, num_steps: int, sample_batch=None):
    """Run ``num_steps`` steps in one ``lax.scan``.

    Either ``batches`` has a leading (num_steps,) axis, or ``sample_batch(key) -> batch``
    draws a batch on device each step (then pass ``batches=None``).  The key travels in the
    carry and is split before every use; returns (state, key, metrics stacked over steps).
    """

    def run(state: TrainState, key: jax.Array, batches=None):
        def body(carry, batch):
            state, key = carry
            key, k_batch, k_step = jax.random.split(key, 3)
            if batch is None:
                batch = sample_batch(k_batch)
            state, metrics = train_step(state, batch, k_step)
            return (state, key), metrics

        (state, key), metrics = jax.lax.scan(body, (state, key), batches, length=num_steps)
        return state, key, metrics

    return run
