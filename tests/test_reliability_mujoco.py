"""MuJoCo's instability warnings are counted per grasp in the check's results (the grasp is
UNSTABLE), never printed raw, and MuJoCo's log file is never written into the working directory."""
import os
import pathlib
import subprocess
import sys
import textwrap

REPO = pathlib.Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent("""
    import numpy as np
    from hgd_jax import sim
    from hgd_jax.shapes import CompoundObject, Primitive
    box = CompoundObject("box", "box", (Primitive("box", (0.02, 0.02, 0.04)),))
    h = np.eye(4)
    h[:3, :3] = np.diag([1.0, -1.0, -1.0])
    h[:3, 3] = np.array([0.0, 0.1, 0.0]) - h[:3, :3] @ np.array([0.0, 0.0, 0.1034])  # in the air beside the box
    # a grip force of 1e12 N accelerates the fingers past MuJoCo's bound at the first step
    r = sim.reference_check(box, np.stack([h, h]), sim.default_config(grip_force=1e12))
    print("RESULT", r.outcome.tolist(), r.warnings.tolist())
""")


def test_instability_is_counted_in_the_result_not_printed(tmp_path):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
               JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", SCRIPT], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    assert "RESULT [4, 4] [1, 1]" in r.stdout  # UNSTABLE (4), one MuJoCo warning each
    assert "QACC" not in r.stdout + r.stderr and "MuJoCo warning" not in r.stderr, r.stderr
    assert list(tmp_path.iterdir()) == []  # no MUJOCO_LOG.TXT
