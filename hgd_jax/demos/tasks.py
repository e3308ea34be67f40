"""Which part of an object each task uses, per category (OakInk intents).

OakInk labels every grasp with an intent: ``use`` (0001), ``hold`` (0002), ``liftup``
(0003), ``handover`` (0004).  :data:`TASK_PARTS` says, for each procedural category
(:mod:`hgd_jax.objects.procedural`) and task, which labelled part a person grasps and
from which side the palm comes:

- ``"side"``: palm towards a surface whose outward normal is roughly horizontal
  (|n_z| < 0.5 in the object frame, +z up);
- ``"top"``: palm facing down onto a surface whose normal points up (n_z > 0.6);
- ``"upper"``: either of the two (n_z > -0.3; never from below).

The choices follow everyday use (a knife is used and held by the handle and handed over
by the blade's spine so the receiver gets the handle; a mug is used by the handle and
held by the body) and stay within what a parallel-jaw gripper of 8 cm opening can do on
these object sizes (a bowl is taken at its rim from above, never across its diameter).
"""
from __future__ import annotations

from typing import NamedTuple

TASKS = ("use", "hold", "liftup", "handover")
INTENT_CODES = {"use": "0001", "hold": "0002", "liftup": "0003", "handover": "0004"}
CODE_TO_TASK = {v: k for k, v in INTENT_CODES.items()}
APPROACHES = ("side", "top", "upper")


class TaskPart(NamedTuple):
    part: str  # part label of the object (CompoundObject primitive part)
    approach: str  # one of APPROACHES


def _t(use, hold, liftup, handover):
    out = {}
    for task, spec in zip(TASKS, (use, hold, liftup, handover)):
        part, approach = spec.split("/")
        out[task] = TaskPart(part, approach)
    return out


# category -> task -> (part, approach)
TASK_PARTS: dict[str, dict[str, TaskPart]] = {
    "apple": _t("body/upper", "body/side", "body/top", "body/side"),
    "banana": _t("body/upper", "body/side", "body/top", "body/upper"),
    "binoculars": _t("barrel/side", "barrel/upper", "bridge/top", "bridge/top"),
    "bottle": _t("body/side", "body/side", "body/side", "neck/side"),
    "bowl": _t("body/top", "body/top", "body/top", "body/top"),
    "cameras": _t("grip/side", "body/upper", "body/top", "body/side"),
    "can": _t("body/side", "body/side", "body/upper", "body/side"),
    "cup": _t("body/side", "body/side", "body/side", "body/side"),
    "cylinder_bottle": _t("body/side", "body/side", "body/upper", "cap/upper"),
    "donut": _t("body/upper", "body/side", "body/top", "body/side"),
    "flashlight": _t("body/upper", "body/upper", "body/top", "head/upper"),
    "fryingpan": _t("handle/upper", "handle/upper", "handle/top", "body/top"),
    "gamecontroller": _t("grip/upper", "grip/upper", "body/top", "body/side"),
    "hammer": _t("handle/upper", "handle/upper", "handle/top", "head/upper"),
    "knife": _t("handle/upper", "handle/upper", "handle/top", "blade/top"),
    "lightbulb": _t("bulb/upper", "bulb/side", "bulb/top", "base/side"),
    "lotion_pump": _t("pump/top", "body/side", "body/side", "body/side"),
    "mouse": _t("body/top", "body/top", "body/side", "body/side"),
    "mug": _t("handle/side", "body/side", "handle/side", "body/side"),
    "pen": _t("body/upper", "body/upper", "body/top", "cap/upper"),
    "phone": _t("body/side", "body/side", "body/side", "body/side"),
    "pincer": _t("handle/top", "handle/top", "handle/top", "jaw/top"),
    "power_drill": _t("handle/side", "handle/side", "handle/side", "body/top"),
    "scissors": _t("handle/top", "handle/top", "handle/top", "blade/top"),
    "screwdriver": _t("handle/upper", "handle/upper", "handle/top", "shaft/upper"),
    "squeezable": _t("body/side", "body/side", "body/top", "body/side"),
    "stapler": _t("head/top", "base/side", "base/side", "base/side"),
    "teapot": _t("handle/side", "handle/side", "handle/side", "lid/top"),
    "toothbrush": _t("handle/upper", "handle/upper", "handle/top", "head/upper"),
    "trigger_sprayer": _t("head/upper", "body/side", "head/top", "body/side"),
    "wineglass": _t("stem/side", "bowl/side", "stem/side", "bowl/side"),
    "wrench": _t("handle/upper", "handle/upper", "handle/top", "head/upper"),
}


def task_part(category: str, task: str) -> TaskPart:
    """(part, approach) that `task` uses on an object of `category`; ValueError if unknown."""
    if task not in TASKS:
        raise ValueError(f"task must be one of {TASKS}, got {task!r}")
    if category not in TASK_PARTS:
        raise ValueError(f"no task table for category {category!r}; known: {', '.join(sorted(TASK_PARTS))}")
    return TASK_PARTS[category][task]


def table_markdown() -> str:
    """The category x task -> part table as markdown (for docs)."""
    rows = ["| category | " + " | ".join(TASKS) + " |", "|---" * (len(TASKS) + 1) + "|"]
    for c in sorted(TASK_PARTS):
        rows.append(f"| {c} | " + " | ".join(f"{TASK_PARTS[c][t].part} ({TASK_PARTS[c][t].approach})"
                                              for t in TASKS) + " |")
    return "\n".join(rows)
