"""The README's "Use from JAX" block runs as written and returns what its comments say."""
import os
import re

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _blocks():
    text = open(os.path.join(ROOT, "README.md")).read()
    section = text.split("## Use from JAX", 1)[1]
    return re.findall(r"```python\n(.*?)```", section, flags=re.S)


def test_use_from_jax_block_runs():
    first = _blocks()[0]
    env = {"__name__": "readme"}
    exec(compile(first, "README.md", "exec"), env)
    g = np.asarray(env["out"].grasps)
    assert g.shape == (8, 4, 4) and np.all(np.isfinite(g))
    np.testing.assert_allclose(g[:, 3], np.tile([0, 0, 0, 1], (8, 1)), atol=1e-6)
    r = g[:, :3, :3]
    np.testing.assert_allclose(r @ np.swapaxes(r, 1, 2), np.tile(np.eye(3), (8, 1, 1)), atol=1e-4)
