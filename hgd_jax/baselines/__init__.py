"""Baselines that turn a human demonstration into gripper grasps without guided diffusion.

``demograsp`` (rule-based) and ``two_stage`` (Ours-TS) are exported here; the two-stage
antipodal baseline is :mod:`hgd_jax.baselines.antipodal` (it imports the NumPy / trimesh
object geometry, so it is not imported with the package).
"""
from hgd_jax.baselines.demograsp import DemoGraspResult, demograsp_detail  # noqa: F401
from hgd_jax.baselines.demograsp import demograsp  # noqa: F401  (shadows the submodule name)
from hgd_jax.baselines.two_stage import two_stage  # noqa: F401  (shadows the submodule name)
