"""Configuration and outcome codes of the grasp-success check (units: SI - metres, seconds, N, kg)."""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

# --- outcome codes ------------------------------------------------------------------
SUCCESS = 0  # object still held between both fingers after lift + shake
COLLISION = 1  # the open hand intersects the object at the start pose
NO_CONTACT = 2  # after closing, the fingers do not both touch the object
SLIPPED = 3  # held after closing but lost (or pivoted / slid away) during lift + shake
UNSTABLE = 4  # the simulation produced non-finite or exploding states
OUTCOME_NAMES = ("success", "collision", "no_contact", "slipped", "unstable")


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static settings of the simulated grasp check.

    Contacts: ``condim`` 4 (sliding + torsional friction; the torsional coefficient
    ``torsional_friction`` m models the finger pads' contact patch, so point contacts
    cannot spin freely); ``multiccd`` gives plain MuJoCo several contact points per
    convex pair, as MJX's manifolds have; ``contact_midpoint`` moves MJX's box / convex
    face contacts midway between the surfaces, where C MuJoCo puts them
    (:func:`hgd_jax.sim.mjx_adapter.midpoint_contacts`; off leaves them on the reference face, as
    MJX places them).
    Physics (MuJoCo option): ``timestep`` s, ``solver_iterations`` / ``ls_iterations``
    of the Newton solver, float32 in MJX.  Hand: ``grip_force`` N per finger (Franka
    datasheet: 70 N continuous), ``finger_damping`` N s/m sets the closing speed
    (grip_force / finger_damping m/s).  Objects: ``density`` kg/m^3 and ``friction``
    override the CompoundObject's values when not None; an object lighter than
    ``min_mass`` kg is simulated at ``min_mass`` (density scaled up: same centre of mass and
    principal axes), because MuJoCo's soft contacts sink the 70 N pads by depths that grow
    as 1/mass (4.3 mm per side into a 2.7 g toothbrush, about 0.6 mm at 20 g), and at
    millimetre depths MJX and plain MuJoCo part; 0 turns the floor off (every object at its
    own mass).  Protocol (seconds / metres /
    radians / Hz): closing for ``close_time`` with gravity off, then gravity on and a
    lift of ``lift_height`` over ``lift_time``, a shake for ``shake_time`` (translation
    ``shake_amplitude`` along the lift axis and rotation ``shake_angle`` about the
    gripper y axis through the grasp centre, at ``shake_frequency``, under a half-sine
    envelope), then a still ``hold_time``.  Gravity points along ``gravity_dir``
    (object frame, unit vector; ``-z`` by default) with magnitude ``gravity``; the hand
    lifts against it.  Thresholds: ``collision_depth`` m of initial penetration counts
    as a collision; a finger "touches" when its distance to the object is below
    ``touch_dist`` m; a grasp whose object, relative to the hand, moved its centre of
    mass more than ``slip_distance`` m or turned more than ``slip_angle`` rad during
    lift + shake counts as slipped even if both fingers still touch it (set them to inf
    for ACRONYM's plain "still between the fingers"); ``max_speed`` m/s flags unstable runs.  ``substeps`` physics steps
    make one scan tick; ``chunk_size`` grasps run per vmapped call.
    MJX contact budget (the MJCF's ``max_geom_pairs`` / ``max_contact_points`` custom numerics,
    read by MJX only; -1: no cap): ``max_geom_pairs`` keeps, per collision function (geom type
    pair), the pairs nearest by bounding sphere before the narrow phase; ``max_contact_points``
    keeps, per condim, the deepest contacts.  Every trial otherwise pays the contact slots of
    every hand-object geom pair of its layout at every step (docs/labels.md); a cap changes
    which contacts exist, so check it against the plain-MuJoCo reference before labelling.
    """

    timestep: float = 0.004
    substeps: int = 5
    solver_iterations: int = 6
    ls_iterations: int = 6
    grip_force: float = 70.0
    finger_damping: float = 350.0
    finger_armature: float = 0.5
    hand_armature: float = 50.0
    density: float | None = None
    min_mass: float = 0.02
    friction: float | None = None
    condim: int = 4
    torsional_friction: float = 0.005
    multiccd: bool = True
    contact_midpoint: bool = True
    contact_solref: tuple[float, float] = (0.01, 1.0)
    contact_solimp: tuple[float, float, float] = (0.95, 0.99, 0.001)
    close_time: float = 0.3
    lift_time: float = 0.3
    lift_height: float = 0.1
    shake_time: float = 0.6
    shake_amplitude: float = 0.02
    shake_angle: float = 0.3
    shake_frequency: float = 2.0
    hold_time: float = 0.1
    gravity: float = 9.81
    gravity_dir: tuple[float, float, float] = (0.0, 0.0, -1.0)
    collision_depth: float = 0.001
    touch_dist: float = 0.002
    slip_distance: float = 0.05
    slip_angle: float = 0.785
    max_speed: float = 20.0
    max_hull_vertices: int = 32
    max_geom_pairs: int = -1
    max_contact_points: int = -1
    chunk_size: int = 256

    def __post_init__(self):
        pos = dict(timestep=self.timestep, grip_force=self.grip_force, finger_damping=self.finger_damping,
                   close_time=self.close_time, gravity=self.gravity, touch_dist=self.touch_dist)
        for k, v in pos.items():
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"SimConfig.{k} must be finite and > 0, got {v!r}")
        for k in _NON_NEGATIVE:
            v = getattr(self, k)
            if v is None and k in ("density", "friction"):
                continue
            if not (v >= 0 and (np.isfinite(v) or k in _MAY_BE_INF)):  # NaN fails v >= 0
                bound = "" if k in _MAY_BE_INF else "finite and "
                raise ValueError(f"SimConfig.{k} must be {bound}>= 0, got {v!r}")
        for k in ("contact_solref", "contact_solimp"):
            if not np.all(np.isfinite(np.asarray(getattr(self, k), float))):
                raise ValueError(f"SimConfig.{k} must be finite, got {getattr(self, k)!r}")
        for k in ("substeps", "solver_iterations", "ls_iterations", "chunk_size", "max_hull_vertices"):
            if int(getattr(self, k)) < 1:
                raise ValueError(f"SimConfig.{k} must be >= 1")
        for k in ("max_geom_pairs", "max_contact_points"):
            v = getattr(self, k)
            if int(v) != v or not (v == -1 or v >= 1):
                raise ValueError(f"SimConfig.{k} must be -1 (no cap) or an integer >= 1, got {v!r}")
        if not (np.isfinite(self.min_mass) and self.min_mass >= 0):
            raise ValueError(f"SimConfig.min_mass must be finite and >= 0, got {self.min_mass!r}")
        g = np.asarray(self.gravity_dir, float)
        if g.shape != (3,) or not np.isclose(np.linalg.norm(g), 1.0, atol=1e-6):
            raise ValueError(f"SimConfig.gravity_dir must be a unit 3-vector, got {self.gravity_dir!r}")

    @property
    def tick(self) -> float:
        """Seconds per scan tick (``substeps * timestep``)."""
        return self.substeps * self.timestep

    def n_ticks(self, seconds: float) -> int:
        return max(1, int(round(seconds / self.tick)))


# fields that must be >= 0 (and not NaN); those in _MAY_BE_INF may be inf ("no limit")
_NON_NEGATIVE = ("finger_armature", "hand_armature", "density", "min_mass", "friction", "torsional_friction",
                 "lift_time", "lift_height", "shake_time", "shake_amplitude", "shake_angle", "shake_frequency",
                 "hold_time", "collision_depth", "slip_distance", "slip_angle", "max_speed")
_MAY_BE_INF = ("slip_distance", "slip_angle", "max_speed")


def default_config(**overrides) -> SimConfig:
    """The default :class:`SimConfig` (4 ms steps, 70 N per finger, ~1.3 s per trial)."""
    return SimConfig(**overrides)


# Fields a record leaves out while they hold these values (their "off"), so that results and
# label shards recorded before the fields existed keep their settings and hashes.
_RECORDED_WHEN_SET = {"max_geom_pairs": -1, "max_contact_points": -1}


def config_record(cfg: SimConfig) -> dict:
    """``dataclasses.asdict(cfg)`` without the contact-budget fields while they are off: what
    results, manifests and settings hashes record of a check's config."""
    out = dataclasses.asdict(cfg)
    for k, off in _RECORDED_WHEN_SET.items():
        if out.get(k) == off:
            del out[k]
    return out


class OverrideError(ValueError):
    """A bad ``FIELD=VALUE`` override of a :class:`SimConfig` field."""


def parse_override(pair: str) -> tuple[str, object]:
    """``"min_mass=0"`` -> ``("min_mass", 0.0)``: one typed :class:`SimConfig` override (tuples
    as comma-separated numbers; the commands' ``--sim-set FIELD=VALUE``).  OverrideError (a
    ValueError) if bad."""
    fields = SimConfig.__dataclass_fields__
    k, sep, v = str(pair).partition("=")
    if not sep or k not in fields:
        raise OverrideError(f"wanted FIELD=VALUE with a SimConfig field, got {pair!r}; fields: {sorted(fields)}")
    default = getattr(SimConfig(), k)
    try:
        if isinstance(default, bool):
            if v.lower() not in ("1", "true", "0", "false"):
                raise ValueError(v)
            return k, v.lower() in ("1", "true")
        if isinstance(default, tuple):
            return k, tuple(float(x) for x in v.split(","))
        if default is None or isinstance(default, float):
            return k, float(v)
        return k, int(v)
    except ValueError:
        raise OverrideError(f"SimConfig.{k}: cannot read {v!r} as {type(default).__name__}") from None


def parse_overrides(pairs) -> dict:
    """``["solver_iterations=4", "min_mass=0"]`` -> ``{"solver_iterations": 4, "min_mass": 0.0}``."""
    return dict(parse_override(p) for p in pairs)


class GraspResult(NamedTuple):
    """Per-grasp results (leading batch axis B).

    outcome: (B,) int32 code (SUCCESS, COLLISION, NO_CONTACT, SLIPPED, UNSTABLE).
    displacement_closing: (B,) m, object translation during closing (world = start gripper frame).
    rotation_closing: (B,) rad, object rotation during closing.
    displacement_shaking: (B,) m, object translation relative to the hand (gripper frame)
        between the end of closing and the end of the protocol.
    rotation_shaking: (B,) rad, object rotation relative to the hand over the same span.
    penetration: (B,) m, deepest initial hand-object penetration (>= 0).
    opening: (B,) m, finger opening (sum of both fingers) at the end of closing.
    warnings: (B,) int32, MuJoCo warning messages raised while simulating the grasp (plain
        MuJoCo's ``reference_check``: sent to the ``hgd_jax.sim.mujoco`` logger, see
        :mod:`hgd_jax.sim.mujoco_log`; MJX raises none, so always 0 there).
    """

    outcome: np.ndarray
    displacement_closing: np.ndarray
    rotation_closing: np.ndarray
    displacement_shaking: np.ndarray
    rotation_shaking: np.ndarray
    penetration: np.ndarray
    opening: np.ndarray
    warnings: np.ndarray
