"""docs/camera.md's frames example runs as written and prints what the page shows under it."""
import contextlib
import io
import os
import re

import numpy as np

from hgd_jax.perception import grasp_file

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _example():
    """(code, the indented output block that follows it) of the first python block under '## Frames'."""
    text = open(os.path.join(ROOT, "docs", "camera.md")).read()
    section = text.split("## Frames", 1)[1].split("\n## ", 1)[0]
    m = re.search(r"```python\n(.*?)```\n\n((?:    [^\n]*\n)+)", section, flags=re.S)
    assert m, "docs/camera.md: no python block followed by its output under '## Frames'"
    return m.group(1), [line[4:] for line in m.group(2).splitlines()]


def test_frames_example_prints_the_documented_output(tmp_path, monkeypatch):
    code, shown = _example()
    monkeypatch.chdir(tmp_path)  # the example writes grasps.json into the working directory
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code, "docs/camera.md", "exec"), {"__name__": "camera_doc"})
    assert out.getvalue().splitlines() == shown
    back = grasp_file.read_grasps(tmp_path / "grasps.json")
    assert back.frame == "base" and back.object == "hammer" and len(back.poses) == 1
    # the pre-grasp backs off 10 cm along the approach axis, and the axis lies in the table plane
    approach = back.poses[0, :3, 2]
    np.testing.assert_allclose(back.poses[0, :3, 3] - back.pregrasp_poses[0, :3, 3], 0.1 * approach, atol=1e-6)
    np.testing.assert_allclose(approach, [-np.sin(0.6), np.cos(0.6), 0.0], atol=1e-5)
