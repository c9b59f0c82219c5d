"""Tests of kdto.detumble.models.load: values against the MJCF read independently, error messages, and
the RobotModel copy helpers."""

import xml.etree.ElementTree as ET

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kdto
import kdto.detumble
from kdto.detumble import models
from kdto.detumble import robot as rb

XML = models.DUAL_ARM_SPACE_ROBOT
LINK_MASSES = [4.0, 2.0, 6.0, 2.0, 6.0, 2.0, 2.0]

_gen_jac = jax.jit(rb.generalized_jacobian)


def _floats(text):
    return np.array([float(x) for x in text.split()])


def _np_quat_to_mat(q):
    w, x, y, z = np.asarray(q) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


@pytest.fixture(scope="module")
def xml_root():
    return ET.parse(XML).getroot()


def _body(root, name):
    found = [b for b in root.iter("body") if b.get("name") == name]
    assert len(found) == 1, name
    return found[0]


def _site(root, name):
    found = [s for s in root.iter("site") if s.get("name") == name]
    assert len(found) == 1, name
    return found[0]


# ---------------------------------------------------------------- values


def test_load_dtype_float64(model):
    leaves = jax.tree_util.tree_leaves(model)
    assert len(leaves) > 20
    for leaf in leaves:
        assert isinstance(leaf, jax.Array)
        assert leaf.dtype == jnp.float64
    assert model.num_joints == 14
    assert model.arm_names == ("left", "right")
    assert model.source == str(XML)


def test_load_float32_on_request():
    m32 = models.load(dtype=jnp.float32)
    for leaf in jax.tree_util.tree_leaves(m32):
        assert leaf.dtype == jnp.float32


def test_link_masses_and_inertias_match_mjcf(model, xml_root):
    for a, arm in enumerate(("left", "right")):
        A = model.arms[a]
        np.testing.assert_array_equal(A.mass, LINK_MASSES)
        for i in range(7):
            body = _body(xml_root, f"{arm}_link{i + 1}")
            inertial = body.find("inertial")
            assert float(inertial.get("mass")) == float(A.mass[i])
            np.testing.assert_allclose(
                A.inertia[i], np.diag(_floats(inertial.get("diaginertia"))), atol=1e-15
            )
            np.testing.assert_allclose(A.com[i], _floats(inertial.get("pos")), atol=1e-15)
            np.testing.assert_allclose(A.body_pos[i], _floats(body.get("pos")), atol=1e-15)
            quat = body.get("quat")
            R = np.eye(3) if quat is None else _np_quat_to_mat(_floats(quat))
            np.testing.assert_allclose(A.body_rot[i], R, atol=1e-15)
            joint = body.find("joint")
            assert joint.get("name") == f"{arm}_j{i + 1}"
            np.testing.assert_allclose(A.joint_axis[i], _floats(joint.get("axis")), atol=1e-15)
            np.testing.assert_allclose(A.joint_pos[i], 0.0, atol=0)
        site = _site(xml_root, f"{arm}_ee")
        np.testing.assert_allclose(A.ee_pos, _floats(site.get("pos")), atol=1e-15)
        np.testing.assert_allclose(A.ee_rot, np.eye(3), atol=1e-15)
        # lengths from the MJCF comment: 0.1 + 2 * 0.4/sqrt(2) + 0.2 along z at zero angles
        np.testing.assert_allclose(
            np.sum(np.asarray(A.body_pos)[:, 2]) + float(A.ee_pos[2]),
            0.1 + 0.8 / np.sqrt(2) + 0.2,
            atol=1e-12,
        )


def test_base_and_target_match_mjcf(model, xml_root):
    base = _body(xml_root, "base").find("inertial")
    assert float(base.get("mass")) == 500.0
    np.testing.assert_allclose(model.base_mass, 500.0, atol=0)
    np.testing.assert_allclose(model.base_inertia, np.diag(_floats(base.get("diaginertia"))))
    np.testing.assert_allclose(model.base_inertia, 50.0 * np.eye(3), atol=0)

    target = _body(xml_root, "target").find("inertial")
    assert float(target.get("mass")) == 100.0
    np.testing.assert_allclose(model.target.mass, 100.0, atol=0)
    np.testing.assert_allclose(model.target.inertia, np.diag(_floats(target.get("diaginertia"))))
    np.testing.assert_allclose(model.target.inertia, 20.0 * np.eye(3), atol=0)

    for k, arm in enumerate(("left", "right")):
        site = _site(xml_root, f"target_grasp_{arm}")
        np.testing.assert_allclose(model.target.grasp_points[k], _floats(site.get("pos")))
        np.testing.assert_allclose(
            model.grasp_rot[k], _np_quat_to_mat(_floats(site.get("quat"))), atol=1e-15
        )
    np.testing.assert_allclose(model.target.grasp_points, [[0, 0.2, 0], [0, -0.2, 0]], atol=0)


def test_q_initial_from_keyframe(model, xml_root):
    key = [k for k in xml_root.iter("key") if k.get("name") == "initial"]
    assert len(key) == 1
    qpos = _floats(key[0].get("qpos"))
    assert qpos.shape == (28,)
    np.testing.assert_allclose(model.q_initial, qpos[7:21], atol=0)


def test_load_mujoco(mj_model):
    assert mj_model.nbody == 1 + 1 + 14 + 1
    assert mj_model.nu == 14
    assert mj_model.neq == 2


# ---------------------------------------------------------------- error messages


def _write(tmp_path, text, name="robot.xml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_modified_copy_still_loads(tmp_path, model):
    """Control for the tests below: an unmodified copy loads to the same model."""
    m = models.load(_write(tmp_path, XML.read_text()))
    for a, b in zip(jax.tree_util.tree_leaves(m), jax.tree_util.tree_leaves(model), strict=True):
        np.testing.assert_array_equal(a, b)


def test_missing_body_is_named(tmp_path):
    text = XML.read_text()
    assert text.count('name="right_link5"') == 1
    p = _write(tmp_path, text.replace('name="right_link5"', 'name="right_link5_renamed"'))
    with pytest.raises(ValueError, match="right_link5"):
        models.load(p)


def test_missing_site_is_named(tmp_path):
    text = XML.read_text()
    site = '<site name="left_ee" pos="0 0 0.2"/>'
    weld = '<weld name="left_grasp" site1="left_ee" site2="target_grasp_left"/>'
    assert text.count(site) == 1 and text.count(weld) == 1
    p = _write(tmp_path, text.replace(site, "").replace(weld, ""))
    with pytest.raises(ValueError, match="left_ee"):
        models.load(p)


def test_missing_target_site_is_named(tmp_path):
    text = XML.read_text()
    site = (
        '<site name="target_grasp_right" pos="0 -0.2 0" '
        'quat="0.7071067811865476 -0.7071067811865476 0 0"/>'
    )
    weld = '<weld name="right_grasp" site1="right_ee" site2="target_grasp_right"/>'
    assert text.count(site) == 1 and text.count(weld) == 1
    p = _write(tmp_path, text.replace(site, "").replace(weld, ""))
    with pytest.raises(ValueError, match="target_grasp_right"):
        models.load(p)


def test_nonexistent_path(tmp_path):
    p = tmp_path / "no_such_robot.xml"
    with pytest.raises(ValueError, match="no_such_robot.xml"):
        models.load(p)
    with pytest.raises(ValueError, match="not found"):
        models.load_mujoco(p)


def test_malformed_xml_raises_value_error(tmp_path):
    p = _write(tmp_path, XML.read_text().replace("</mujoco>", ""))
    with pytest.raises(ValueError, match="robot.xml"):
        models.load(p)


# ---------------------------------------------------------------- with_base / with_target


def _leaves_by_path(m):
    return {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_flatten_with_path(m)[0]}


def _assert_only_changed(old, new, changed):
    a, b = _leaves_by_path(old), _leaves_by_path(new)
    assert a.keys() == b.keys()
    assert set(changed) <= a.keys()
    for key in a:
        assert b[key].dtype == a[key].dtype, key
        if key in changed:
            continue
        np.testing.assert_array_equal(b[key], a[key], err_msg=key)
    assert jax.tree_util.tree_structure(old) == jax.tree_util.tree_structure(new)


def test_with_base(model):
    m2 = model.with_base(mass=750.0)
    _assert_only_changed(model, m2, {".base_mass"})
    np.testing.assert_array_equal(m2.base_mass, 750.0)
    np.testing.assert_array_equal(model.base_mass, 500.0)  # the original is untouched

    m3 = model.with_base(inertia=[10.0, 20.0, 30.0])
    _assert_only_changed(model, m3, {".base_inertia"})
    np.testing.assert_array_equal(m3.base_inertia, np.diag([10.0, 20.0, 30.0]))

    full = np.array([[40.0, 1.0, 0.0], [1.0, 45.0, 2.0], [0.0, 2.0, 50.0]])
    m4 = model.with_base(mass=600.0, inertia=full)
    _assert_only_changed(model, m4, {".base_mass", ".base_inertia"})
    np.testing.assert_array_equal(m4.base_inertia, full)
    _assert_only_changed(model, model.with_base(), set())


def test_with_target(model):
    m2 = model.with_target(mass=250.0)
    _assert_only_changed(model, m2, {".target.mass"})
    np.testing.assert_array_equal(m2.target.mass, 250.0)
    np.testing.assert_array_equal(model.target.mass, 100.0)

    m3 = model.with_target(inertia=[1.0, 2.0, 3.0])
    _assert_only_changed(model, m3, {".target.inertia"})
    np.testing.assert_array_equal(m3.target.inertia, np.diag([1.0, 2.0, 3.0]))

    gp = np.array([[0.0, 0.3, 0.1], [0.0, -0.3, 0.1]])
    m4 = model.with_target(mass=50.0, inertia=np.eye(3) * 7.0, grasp_points=gp)
    _assert_only_changed(model, m4, {".target.mass", ".target.inertia", ".target.grasp_points"})
    np.testing.assert_array_equal(m4.target.grasp_points, gp)
    assert isinstance(m4.target, kdto.detumble.TargetParams)
    _assert_only_changed(model, model.with_target(), set())


def test_modified_models_work_under_jit(model, tmp_path):
    q = jnp.asarray(np.random.default_rng(0).uniform(-2.0, 2.0, 14))
    J0 = np.asarray(_gen_jac(model, q))
    heavy = model.with_base(mass=5000.0, inertia=[500.0, 400.0, 300.0])
    Jh = np.asarray(_gen_jac(heavy, q))
    # the same model loaded from an edited MJCF
    text = XML.read_text()
    base = '<inertial pos="0 0 0" mass="500" diaginertia="50 50 50"/>'
    assert text.count(base) == 1
    edited = text.replace(base, '<inertial pos="0 0 0" mass="5000" diaginertia="500 400 300"/>')
    from_file = models.load(_write(tmp_path, edited))
    for a, b in zip(
        jax.tree_util.tree_leaves(heavy), jax.tree_util.tree_leaves(from_file), strict=True
    ):
        np.testing.assert_allclose(a, b, rtol=1e-15, atol=0)
    np.testing.assert_allclose(Jh, _gen_jac(from_file, q), rtol=1e-12, atol=1e-12)
    # a heavier base moves less, so J_g approaches the fixed-base Jacobian
    Jm = np.asarray(jax.jit(rb.manipulator_jacobians)(model, q))
    Jfixed = np.zeros((12, 14))
    Jfixed[:6, :7], Jfixed[6:, 7:] = Jm[0], Jm[1]
    assert np.abs(Jh - Jfixed).max() < np.abs(J0 - Jfixed).max()
    assert np.abs(Jh - J0).max() > 1e-3
    # the target is not part of the robot's momentum: J_g ignores it
    other = model.with_target(mass=1.0, inertia=[1.0, 1.0, 1.0], grasp_points=np.zeros((2, 3)))
    np.testing.assert_allclose(_gen_jac(other, q), J0, atol=1e-14)
    # a batch of base masses through vmap
    masses = jnp.asarray([250.0, 500.0, 1000.0])
    Jb = jax.jit(jax.vmap(lambda mass: rb.generalized_jacobian(model.with_base(mass=mass), q)))(
        masses
    )
    np.testing.assert_allclose(Jb[1], J0, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(Jb[2], _gen_jac(model.with_base(mass=1000.0), q), atol=1e-12)
