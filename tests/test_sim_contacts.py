"""MJX face contacts placed midway between the surfaces (hgd_jax.sim.mjx_adapter.midpoint_contacts),
as in C MuJoCo, and the adapter's version gate."""
import jax
import mujoco
import numpy as np
import pytest

from hgd_jax import sim
from hgd_jax.objects import make_object
from hgd_jax.sim import mjx_adapter
from hgd_jax.sim.mjx_adapter import mjx

# a fixed box and a free box overlapping by 4 mm along x (a thin object deep in a pad)
OVERLAP = 0.004
XML = f"""<mujoco><worldbody>
  <geom name="pad" type="box" size="0.0076 0.00875 0.00825" pos="-0.0076 0 0"/>
  <body pos="{0.006 - OVERLAP} 0 0.002"><freejoint/><geom name="obj" type="box" size="0.006 0.005 0.004"/></body>
</worldbody></mujoco>"""


def _contacts(m, d):
    dist, pos = np.asarray(mjx_adapter.contact_dist(d)), np.asarray(mjx_adapter.contact_pos(d))
    return pos[dist < 0]


def test_contact_points_sit_midway_like_c_mujoco():
    m = mujoco.MjModel.from_xml_string(XML)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    c_pos = np.array([d.contact.pos[i] for i in range(d.ncon)])
    assert d.ncon >= 4 and np.allclose(c_pos[:, 0], -OVERLAP / 2, atol=1e-6)  # C: midway between the faces
    mx, dx = mjx.put_model(m, impl="jax"), mjx.put_data(m, mujoco.MjData(m), impl="jax")
    with mjx_adapter.midpoint_contacts():
        assert mjx_adapter.active()
        mid = _contacts(m, jax.jit(mjx.forward)(mx, dx))
    assert not mjx_adapter.active()  # off again after the block
    # a new function, traced outside the block (jit would reuse mjx.forward's trace from inside it)
    plain = _contacts(m, jax.jit(lambda m_, d_: mjx.forward(m_, d_))(mx, dx))
    with mjx_adapter.midpoint_contacts(), mjx_adapter.midpoint_contacts(enabled=False):
        off = _contacts(m, jax.jit(lambda m_, d_: mjx.forward(m_, d_))(mx, dx))  # a disabled inner block
    np.testing.assert_array_equal(off, plain)
    assert len(mid) == len(plain) >= 4
    assert np.allclose(mid[:, 0], -OVERLAP / 2, atol=1e-5)
    assert np.allclose(np.abs(plain[:, 0] + OVERLAP / 2), OVERLAP / 2, atol=1e-5)  # on one of the two faces
    # same points apart from x: the correction moves along the normal only
    key = lambda p: np.lexsort(np.round(p[:, 1:] * 1e5).T)
    np.testing.assert_allclose(mid[key(mid), 1:], plain[key(plain), 1:], atol=1e-6)


def test_disabled_and_nested_blocks():
    with mjx_adapter.midpoint_contacts(enabled=False):
        assert not mjx_adapter.active()
    with mjx_adapter.midpoint_contacts():
        with mjx_adapter.midpoint_contacts():
            assert mjx_adapter.active()
        assert mjx_adapter.active()  # leaving the inner block keeps the outer one's setting
        with mjx_adapter.midpoint_contacts(enabled=False):
            assert not mjx_adapter.active()
        assert mjx_adapter.active()
    assert not mjx_adapter.active()


def test_blocks_are_per_thread():
    import threading
    seen = []
    with mjx_adapter.midpoint_contacts():
        t = threading.Thread(target=lambda: seen.append(mjx_adapter.active()))
        t.start()
        t.join()
        assert mjx_adapter.active()
    assert seen == [False]  # another thread's traces keep MJX's own contact points


@pytest.mark.parametrize("version, ok", [((3, 17, 0), True), ((3, 17, 5), True), ((3, 16, 2), False),
                                         ((4, 0, 0), False), ((), False)])
def test_version_gate(version, ok):
    if ok:
        mjx_adapter.require_known_version(version)
    else:
        with pytest.raises(sim.UnsupportedMJXError, match="KNOWN_VERSIONS"):
            mjx_adapter.require_known_version(version)


def test_unknown_mjx_version_fails_before_building(monkeypatch):
    monkeypatch.setattr(mjx_adapter, "installed_version", lambda: (3, 99, 0))
    with pytest.raises(sim.UnsupportedMJXError, match=r"installed mujoco-mjx is 3\.99\.0"):
        sim.make_check_fn([make_object("toothbrush", 2000000)])
    with pytest.raises(sim.UnsupportedMJXError):
        sim.make_checker([make_object("toothbrush", 2000000)])
    # plain MuJoCo does not need MJX's internals
    assert sim.reference_check(make_object("toothbrush", 2000000), TOOTHBRUSH_POSE[None]).outcome.shape == (1,)


# A grasp of the benchmark (HGDiffuser-1 on the 2.7 g test toothbrush, centre 4.8 cm from the
# centre of mass): at the toothbrush's own mass (min_mass=0: no mass floor) the pads sink
# 4.3 mm into the handle.  Plain MuJoCo holds it; MJX with contact points on one face pivots it
# out of the hand during the shake.
TOOTHBRUSH_POSE = np.array([[0.027073479, 0.990647673, -0.133731873, -0.024796],
                            [0.999627704, -0.026376526, 0.0069808, -0.000629],
                            [0.003388131, -0.13387108, -0.990992964, 0.097116],
                            [0.0, 0.0, 0.0, 1.0]])


@pytest.mark.slow
def test_thin_light_object_agrees_with_plain_mujoco():
    obj = make_object("toothbrush", 2000000)
    cfg = sim.default_config(chunk_size=1, min_mass=0.0)  # the deep-contact case the midpoints fix
    ref = sim.reference_check(obj, TOOTHBRUSH_POSE[None], cfg)
    got = sim.check_grasps(obj, TOOTHBRUSH_POSE[None], cfg)
    assert ref.outcome[0] == sim.SUCCESS
    assert got.outcome[0] == ref.outcome[0], sim.OUTCOME_NAMES[got.outcome[0]]
    assert got.rotation_shaking[0] < 0.2 and abs(got.opening[0] - ref.opening[0]) < 5e-4


def test_min_mass_keeps_the_pads_shallow():
    # the same grasp in plain MuJoCo: millimetres deep at the toothbrush's 2.7 g, not at 20 g
    obj = make_object("toothbrush", 2000000)
    at = lambda m: sim.reference_check(obj, TOOTHBRUSH_POSE[None], sim.default_config(min_mass=m))
    own, floored = at(0.0), at(0.02)
    assert own.outcome[0] == floored.outcome[0] == sim.SUCCESS
    assert floored.opening[0] - own.opening[0] > 5e-3  # the pads sink > 2.5 mm less per side
