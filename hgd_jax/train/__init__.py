"""Training the score network, and its parameter files.

- :mod:`hgd_jax.train.step`: the pure optax train step on the DSM loss (``make_train_step``).
- :mod:`hgd_jax.train.loop`: device-resident data, data parallelism, resumable checkpoints.
- :mod:`hgd_jax.train.checkpoint`: portable ``.npz`` parameter files with their config.
- :mod:`hgd_jax.train.pretrained`: the shipped checkpoints (``load_pretrained``).
"""
