"""Simulated grasp-success check: floating Franka hand + free object in MuJoCo MJX, batched.

Public interface (units: metres, seconds, newtons; poses map gripper-frame points to
object-frame points, ``p_obj = R p_grip + t``; approach +z, closing along x, grasp
centre at 0.1034 m along z - see :mod:`hgd_jax.gripper`):

- ``default_config(**overrides) -> SimConfig`` - frozen settings (timestep, substeps,
  solver iterations, grip force, shake amplitude / frequency, thresholds, chunk size);
  ``parse_override("min_mass=0")`` / ``parse_overrides([...])`` read typed ``FIELD=VALUE``
  overrides (the command lines' ``--sim-set``, from ``experiments.cli``).
- ``make_check_fn(objects, config=None) -> check`` - the pure check: ``check(obj_index (...,)
  int, poses (..., 4, 4)) -> GraspResult`` of JAX arrays (...), callable inside ``jax.jit`` /
  ``jax.vmap`` of other JAX code; every grasp runs the whole protocol, and values are not
  checked (validate first, or use ``GraspChecker``).
- ``make_checker(objects, config=None) -> GraspChecker`` - pads the objects to one
  geom layout, stacks their MJX models and jits the protocol once (checkers whose objects
  share a layout, config and chunk size share that compiled function);
  ``checker.check(obj_index (B,) int, poses (B, 4, 4)) -> GraspResult`` validates, skips
  collisions after a cheap first pass, and runs the same function as ``check_fn`` in chunks
  of ``config.chunk_size`` grasps (numpy results); ``checker.check_fn`` is that pure function.
- ``check_grasps(obj, poses, config=None) -> GraspResult`` - one object (compiles once per
  layout, config and chunk size; later objects of that layout reuse it).
- ``reference_check(obj, poses, config=None) -> GraspResult`` - the same protocol in
  plain MuJoCo (CPU, float64, one grasp at a time): the reference for MJX.
- ``from_trimesh(mesh, ...) -> CompoundObject`` - any mesh as <= 16 small convex hulls (CoACD,
  ``decomposition.decompose``; holes stay open); ``fidelity`` measures how well they stand in.
- ``GraspResult`` fields: ``outcome`` (int codes ``SUCCESS, COLLISION, NO_CONTACT,
  SLIPPED, UNSTABLE``; names in ``OUTCOME_NAMES``), ``displacement_closing`` /
  ``rotation_closing`` (m / rad, object motion while the fingers close),
  ``displacement_shaking`` / ``rotation_shaking`` (m / rad, object motion relative to
  the hand during lift + shake), ``penetration`` (m, at the start), ``opening`` (m),
  ``warnings`` (MuJoCo warnings raised for the grasp: plain MuJoCo only, logged to the
  ``hgd_jax.sim.mujoco`` logger instead of ``MUJOCO_LOG.TXT``; 0 for MJX).
- ``UnsupportedMJXError`` - raised by ``make_check_fn`` / ``make_checker`` on a mujoco-mjx
  version whose internals :mod:`hgd_jax.sim.mjx_adapter` was not checked against.

- ``cpu_deadlock``: on a CPU backend with jaxlib < 0.11, MJX chunks of more than
  ``cpu_deadlock.CPU_SAFE_CHUNK`` (128) grasps can deadlock jaxlib's batched LAPACK Cholesky;
  ``GraspChecker.check`` warns there, the command lines default to 128.

Modules: ``mjx_adapter`` (every use of MJX internals, the version gate, the quiet MJX import),
``mujoco_log`` (MuJoCo warnings to Python logging), ``protocol`` (the traced protocol and the
checker), ``reference`` (plain MuJoCo), ``objects`` / ``mjcf`` (scene building), ``trajectory``
(the hand motion), ``config``.  Importing this package prints nothing.

Protocol and design notes: ``docs/sim.md``.
"""
from hgd_jax.sim.config import (COLLISION, NO_CONTACT, OUTCOME_NAMES, SLIPPED, SUCCESS, UNSTABLE, GraspResult,
                                SimConfig, config_record, default_config, parse_override, parse_overrides)
from hgd_jax.sim.mjx_adapter import UnsupportedMJXError
from hgd_jax.sim.decomposition import DecompositionConfig, decompose
from hgd_jax.sim.objects import Layout, from_trimesh
from hgd_jax.sim.protocol import GraspChecker, check_grasps, make_check_fn, make_checker
from hgd_jax.sim.reference import reference_check

__all__ = ["COLLISION", "NO_CONTACT", "OUTCOME_NAMES", "SLIPPED", "SUCCESS", "UNSTABLE", "GraspResult", "SimConfig",
           "config_record", "default_config", "Layout", "from_trimesh", "DecompositionConfig", "decompose", "GraspChecker", "check_grasps", "make_check_fn",
           "make_checker", "reference_check", "UnsupportedMJXError", "parse_override", "parse_overrides"]
