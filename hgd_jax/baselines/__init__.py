"""Baselines that turn a human demonstration into gripper grasps without guided diffusion."""
from hgd_jax.baselines.antipodal import AntipodalBaselineResult, antipodal_two_stage  # noqa: F401
from hgd_jax.baselines.demograsp import DemoGraspResult, demograsp_detail  # noqa: F401
from hgd_jax.baselines.demograsp import demograsp  # noqa: F401  (shadows the submodule name)
from hgd_jax.baselines.two_stage import two_stage  # noqa: F401  (shadows the submodule name)
