"""Diffusion on SE(3): noise, score matching, the guided samplers.

- :mod:`hgd_jax.diffusion.score_matching`: noise levels, network units, the score
  function of a network, the denoising-score-matching loss.
- :mod:`hgd_jax.diffusion.langevin`: annealed Langevin dynamics on SE(3) built from any
  score function (``make_langevin_sampler``), guidance composition (``guided_score``).
- :mod:`hgd_jax.diffusion.probability_flow`: the few-step probability-flow sampler on SE(3)
  (Heun steps over Karras noise levels, ``make_flow_sampler``, ``FlowConfig``): 15 network
  calls against the Langevin schedule's 190, same score function and guidance.
- :mod:`hgd_jax.diffusion.guidance`: the task constraints L = beta * L_region + L_direct
  (and the optional collision / pad terms) as differentiable per-grasp losses.
- :mod:`hgd_jax.diffusion.grasp_sampler`: one object's grasps: encode the cloud, run the
  (guided) sampler (``make_grasp_sampler``, jit it, vmap it over objects).
"""
