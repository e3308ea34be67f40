"""Grasp generation for one object: encode the cloud, run a (guided) sampler on SE(3).

Two schedules, chosen by the type of the sampler config: a
:class:`hgd_jax.diffusion.langevin.SamplerConfig` runs the paper's annealed Langevin
dynamics (70 levels x 2 steps + 50 refine steps by default, 190 network calls); a
:class:`hgd_jax.diffusion.probability_flow.FlowConfig` runs the few-step
probability-flow sampler (Heun steps, 15 network calls by default).  Both take the same
score function, guidance composition and :class:`SamplerKnobs`.

:func:`make_grasp_sampler` returns a pure function (jit it once, vmap it over objects);
:func:`sample_grasps` is a cached, jitted convenience around it.  Inputs and outputs
are metres in the object frame; poses map gripper-frame points to object-frame points.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from hgd_jax import se3, validation
from hgd_jax.diffusion import score_matching as diffusion
from hgd_jax.diffusion import guidance
from hgd_jax.nn import score_network as model_lib
from hgd_jax.diffusion import langevin as sampler_lib
from hgd_jax.diffusion import probability_flow


def schedule_parts(sampler_cfg):
    """(run, level times table, guidance_schedule) of a sampler config (NumPy / pure
    functions only: no array work).  SamplerConfig: annealed Langevin; FlowConfig: the
    probability-flow sampler."""
    if isinstance(sampler_cfg, sampler_lib.SamplerConfig):
        return (sampler_lib.make_langevin_sampler(sampler_cfg), sampler_lib.level_times(sampler_cfg),
                sampler_lib.guidance_schedule)
    if isinstance(sampler_cfg, probability_flow.FlowConfig):
        return (probability_flow.make_flow_sampler(sampler_cfg), probability_flow.level_times(sampler_cfg),
                probability_flow.guidance_schedule)
    raise ValueError(f"sampler_cfg must be a SamplerConfig or FlowConfig, got {type(sampler_cfg).__name__}")


def num_calls(sampler_cfg) -> int:
    """Score-network calls per grasp of a sampler config."""
    if isinstance(sampler_cfg, sampler_lib.SamplerConfig):
        return sampler_cfg.num_steps
    if isinstance(sampler_cfg, probability_flow.FlowConfig):
        return sampler_cfg.num_calls
    raise ValueError(f"sampler_cfg must be a SamplerConfig or FlowConfig, got {type(sampler_cfg).__name__}")


def make_grasp_sampler(model_cfg: model_lib.ModelConfig, sampler_cfg,
                       num_grasps: int, *, guided: bool = True, init: str = "prior",
                       prior_trans_std: float = 1.0, collision: bool = False, pads: bool = False):
    """Build ``fn(params, cloud, key, knobs, target, gknobs, init_pose) -> poses (num_grasps, 4, 4)``.

    sampler_cfg: :class:`SamplerConfig` (annealed Langevin) or :class:`FlowConfig`
    (probability flow).  cloud (N, 3) metres; knobs: :class:`SamplerKnobs`; target: :class:`GraspTarget`
    (ignored when not guided); gknobs: :class:`GuidanceKnobs` (``gamma`` acts only with
    ``collision=True``: the guidance then also descends ``gamma * penetration``, not in the
    paper and ~6x the CPU cost per step at 100 grasps; ``pad_weight`` likewise only with
    ``pads=True``: ``pad_weight * pads_off_contacts``, which needs ``target.contacts``); init_pose: (4, 4) metres,
    used when ``init == "pose"`` (every chain starts there, as the authors' code starts at
    the hand-derived pose) and ignored for ``init == "prior"``.
    """
    if init not in ("prior", "pose"):
        raise ValueError(f"init must be 'prior' or 'pose', got {init!r}")
    run, times, schedule = schedule_parts(sampler_cfg)

    def fn(params, cloud, key, knobs, target, gknobs, init_pose):
        norm = diffusion.normalize_cloud(cloud, model_cfg.trans_scale)
        feat = model_lib.encode_object(params, norm.cloud, model_cfg)  # (D,)
        score = diffusion.make_score_fn(params, feat, model_cfg, times)
        extra = {}
        if guided:
            def loss(rot, trans_n):
                trans = diffusion.from_network(trans_n, norm)
                return guidance.guidance_loss(rot, trans, target, cloud, gknobs, collision=collision, pads=pads)
            score = sampler_lib.guided_score(score, loss, schedule(sampler_cfg, knobs))
            if isinstance(sampler_cfg, probability_flow.FlowConfig) and sampler_cfg.guidance_substeps:
                extra["guide"] = sampler_lib.tangent_grad(loss)  # the flow's guidance sub-steps
        key, k_init = jax.random.split(key)
        rot0, trans0 = sampler_lib.initial_grasps(k_init, num_grasps, init, init_pose, norm, prior_trans_std)
        rot, trans_n = run(score, rot0, trans0, key, knobs, **extra)
        # re-orthonormalise against float drift after many left-multiplications
        rot = se3.quat_to_matrix(se3.matrix_to_quat(rot))
        return se3.make_pose(rot, diffusion.from_network(trans_n, norm))  # (B, 4, 4)

    return fn


@functools.lru_cache(maxsize=64)
def _jitted(model_cfg, sampler_cfg, num_grasps, guided, init):
    return jax.jit(make_grasp_sampler(model_cfg, sampler_cfg, num_grasps, guided=guided, init=init))


def identity_target() -> guidance.GraspTarget:
    return guidance.GraspTarget(jnp.zeros(3), jnp.eye(3))


def sample_grasps(params, cloud, key, *, model_cfg, sampler_cfg=sampler_lib.SamplerConfig(),
                  num_grasps: int = 1, knobs=None, target=None, guidance_knobs=None,
                  init_pose=None):
    """Jitted, cached sampling for one object. Unguided when ``target is None``."""
    validation.check_cloud(cloud)
    if int(num_grasps) < 1:
        raise ValueError(f"num_grasps must be >= 1, got {num_grasps}")
    if init_pose is not None:
        validation.check_poses(init_pose, "init_pose")
        if tuple(np.shape(init_pose)) != (4, 4):
            raise ValueError(f"init_pose must be one (4, 4) pose, got {np.shape(init_pose)}")
    if target is not None:
        validation.check_finite_array(target.point, (3,), "target.point")
        validation.check_poses(se3.make_pose(jnp.asarray(target.rot, jnp.float32), jnp.zeros(3)), "target.rot")
    knobs = sampler_lib.default_knobs() if knobs is None else knobs
    gknobs = guidance.default_knobs() if guidance_knobs is None else guidance_knobs
    guided = target is not None
    init = "prior" if init_pose is None else "pose"
    fn = _jitted(model_cfg, sampler_cfg, int(num_grasps), guided, init)
    return fn(params, jnp.asarray(cloud, jnp.float32), key, knobs,
              identity_target() if target is None else target, gknobs,
              jnp.eye(4) if init_pose is None else jnp.asarray(init_pose, jnp.float32))


def make_sharded_sampler(model_cfg: model_lib.ModelConfig, sampler_cfg,
                         num_grasps: int, mesh, *, guided: bool = True, init: str = "prior"):
    """Many objects x ``num_grasps`` grasps, objects split over the devices of ``mesh``.

    ``mesh``: a 1-d :class:`jax.sharding.Mesh` with axis ``"data"`` (:func:`hgd_jax.train.loop.data_mesh`).
    Returns the jitted ``fn(params, clouds (O, N, 3), keys (O, 2), knobs, targets (O-batched
    GraspTarget), gknobs, init_pose (4, 4)) -> poses (O, num_grasps, 4, 4)``; parameters and
    knobs are replicated, every per-object input and the output are sharded along the
    object axis (no communication: each device samples its own objects).  O must be a
    multiple of the number of devices.  Same results as ``jax.vmap`` of
    :func:`make_grasp_sampler` on one device.
    """
    from jax.sharding import NamedSharding, PartitionSpec as P
    per_object = jax.vmap(make_grasp_sampler(model_cfg, sampler_cfg, num_grasps, guided=guided, init=init),
                          in_axes=(None, 0, 0, None, 0, None, None))
    split, rep = NamedSharding(mesh, P("data")), NamedSharding(mesh, P())
    jitted = jax.jit(per_object, in_shardings=(rep, split, split, rep, split, rep, rep), out_shardings=split)
    n_dev = mesh.devices.size

    def fn(params, clouds, keys, knobs, targets, gknobs, init_pose):
        if clouds.ndim != 3 or clouds.shape[0] % n_dev:
            raise ValueError(f"clouds must be (O, N, 3) with O a multiple of the {n_dev} devices, "
                             f"got {tuple(clouds.shape)}")
        return jitted(params, clouds, keys, knobs, targets, gknobs, init_pose)

    fn.jitted = jitted
    return fn
