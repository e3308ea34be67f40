"""The simulator is quiet: importing it prints nothing, and MuJoCo's warnings reach Python's
logging (counted) instead of the console and ``MUJOCO_LOG.TXT`` in the working directory."""
import logging
import os
import pathlib
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from hgd_jax import sim
from hgd_jax.shapes import CompoundObject, Primitive
from hgd_jax.sim import mjx_adapter, mujoco_log

REPO = pathlib.Path(__file__).resolve().parents[1]
BOX = CompoundObject("box", "box", (Primitive("box", (0.02, 0.02, 0.04)),))
BALL_XML = '<mujoco><worldbody><body><freejoint/><geom size="0.1"/></body></worldbody></mujoco>'


@pytest.mark.parametrize("module", ["hgd_jax", "hgd_jax.sim"])
def test_import_prints_nothing(module, tmp_path):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run([sys.executable, "-c", f"import {module}"], cwd=tmp_path, env=env, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert (r.stdout, r.stderr) == ("", "")
    assert list(tmp_path.iterdir()) == []


def test_only_the_missing_warp_lines_are_dropped():
    text = ("Failed to import warp: No module named 'warp'\n"
            "Failed to import mujoco_warp: No module named 'warp'\n"
            "Failed to import warp: CUDA driver version is insufficient\n"  # a broken install: kept
            "Failed to import mujoco_warp: No module named 'warp'  (and more)\n"
            "something else\n")
    assert mjx_adapter.without_optional_backend_lines(text) == (
        "Failed to import warp: CUDA driver version is insufficient\n"
        "Failed to import mujoco_warp: No module named 'warp'  (and more)\n"
        "something else\n")


def _unstable_step():
    """One plain-MuJoCo step from a NaN position: MuJoCo warns (bad QPOS) and resets the state."""
    m = mujoco.MjModel.from_xml_string(BALL_XML)
    d = mujoco.MjData(m)
    d.qpos[0] = np.nan
    mujoco.mj_step(m, d)
    return d


def test_warnings_go_to_logging_not_to_a_file(tmp_path, monkeypatch, caplog, capfd):
    monkeypatch.chdir(tmp_path)
    before = mujoco.get_mju_user_warning()
    with caplog.at_level(logging.WARNING, logger=mujoco_log.LOGGER.name):
        with mujoco_log.routed() as outer:
            with mujoco_log.routed() as inner:
                d = _unstable_step()
            _unstable_step()
    assert d.warning[mujoco.mjtWarning.mjWARN_BADQPOS].number == 1  # MuJoCo did warn
    assert (inner.n, outer.n) == (1, 2)  # nested blocks all count
    msgs = [r.getMessage() for r in caplog.records if r.name == "hgd_jax.sim.mujoco"]
    assert len(msgs) == 2 and all("QPOS" in m for m in msgs)
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists() and list(tmp_path.iterdir()) == []
    assert "QPOS" not in capfd.readouterr().out  # MuJoCo printed nothing itself
    assert mujoco.get_mju_user_warning() is before  # the previous handler is back


def test_reference_check_counts_its_warnings(tmp_path, monkeypatch, caplog):
    # a grip force of 1e12 N accelerates the fingers past MuJoCo's bound at the first step
    monkeypatch.chdir(tmp_path)
    h = np.eye(4)
    h[:3, :3] = np.diag([1.0, -1.0, -1.0])
    h[:3, 3] = np.array([0.0, 0.1, 0.0]) - h[:3, :3] @ np.array([0.0, 0.0, 0.1034])  # in the air beside BOX
    with caplog.at_level(logging.WARNING, logger=mujoco_log.LOGGER.name):
        bad = sim.reference_check(BOX, h[None], sim.default_config(grip_force=1e12))
        calm = sim.reference_check(BOX, np.stack([h, h]))
    assert bad.outcome.tolist() == [sim.UNSTABLE] and bad.warnings.tolist() == [1]
    assert calm.outcome.tolist() == [sim.NO_CONTACT] * 2 and calm.warnings.tolist() == [0, 0]
    assert bad.warnings.dtype == np.int32
    assert [r.name for r in caplog.records if "QACC" in r.getMessage()] == ["hgd_jax.sim.mujoco"]
    assert list(tmp_path.iterdir()) == []


_WITHOUT_MJX = """
import sys
sys.modules["mujoco.mjx"] = None  # as if mujoco-mjx were not installed: its import raises ImportError
import numpy as np
from hgd_jax import sim
from hgd_jax.shapes import CompoundObject, Primitive
box = CompoundObject("box", "box", (Primitive("box", (0.02, 0.02, 0.04)),))
h = np.eye(4)
h[:3, :3] = np.diag([1.0, -1.0, -1.0])
h[:3, 3] = np.array([0.0, 0.1, 0.0]) - h[:3, :3] @ np.array([0.0, 0.0, 0.1034])
print(sim.reference_check(box, h[None]).outcome.tolist() == [sim.NO_CONTACT])
try:
    sim.make_checker([box])
except ImportError as e:
    print("mujoco-mjx" in str(e))
"""


def test_plain_mujoco_check_works_without_mjx(tmp_path):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run([sys.executable, "-c", _WITHOUT_MJX], cwd=tmp_path, env=env, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["True", "True"], r.stdout
