"""hgd-jax: pure-JAX HGDiffuser (human-guided SE(3) grasp diffusion)."""
from hgd_jax import se3, gripper  # noqa: F401

__version__ = "0.1.0"
