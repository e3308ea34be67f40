"""The score network and its layers, as pure ``init`` / ``apply`` pairs on dict pytrees.

- :mod:`hgd_jax.nn.layers`: dense, layer norm, MLP, attention, adaLN-Zero blocks.
- :mod:`hgd_jax.nn.vn_pointnet`: the Vector-Neuron PointNet object encoder (SO(3)-equivariant).
- :mod:`hgd_jax.nn.score_network`: s_theta(H, sigma, X_o), DiT or MLP backbone; ``ModelConfig``.
- :mod:`hgd_jax.nn.fused_dit`: the DiT forward as one Pallas kernel (GPU, sampling only).
"""
