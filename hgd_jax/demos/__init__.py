"""Synthetic human grasp demonstrations for task-oriented grasping (OakInk intents).

- :mod:`~hgd_jax.demos.tasks`: category x task -> part (and palm approach) table.
- :mod:`~hgd_jax.demos.generator`: :func:`generate_demo` places a hand on that part and
  closes the fingers onto the surface (``jax.grad`` on a contact / penetration objective).
- :mod:`~hgd_jax.demos.dataset`: versioned demo sets in OakInk's ``hand_param.pkl`` layout.
- :mod:`~hgd_jax.demos.sdf`: differentiable signed distance of a CompoundObject.
- :mod:`~hgd_jax.demos.cases`: benchmark cases (a demonstration, its object, clouds, target).
- :mod:`~hgd_jax.demos.scoring`: simulated outcome and task compliance of grasps on cases.

Object frame, metres, everywhere.
"""
from hgd_jax.demos.dataset import DEMO_SET_VERSION, DemoRecord, DemoSpec, demo_specs, load_or_write, read_demo_set, \
    write_demo_set
from hgd_jax.demos.generator import Demo, DemoConfig, generate_demo
from hgd_jax.demos.tasks import INTENT_CODES, TASK_PARTS, TASKS, TaskPart, task_part

__all__ = ["DEMO_SET_VERSION", "Demo", "DemoConfig", "DemoRecord", "DemoSpec", "INTENT_CODES", "TASKS",
           "TASK_PARTS", "TaskPart", "demo_specs", "generate_demo", "load_or_write", "read_demo_set", "task_part",
           "write_demo_set"]
