"""Rotations that aim bones (harvest_tasks/geometry/bone_rotation.py) against closed forms: the
minimal swing, ZXY Euler angles and their inverse, the body axes."""

from __future__ import annotations

import numpy as np
import pytest

from harvest_tasks.geometry.bone_rotation import body_axes, euler_zxy, rotation_zxy, swing_rotation


def elementary(axis: int, degrees: float) -> np.ndarray:
    """The closed-form rotation by `degrees` about coordinate axis `axis` (0 x, 1 y, 2 z)."""
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r



def test_swing_takes_the_source_onto_the_target_about_their_normal_by_their_angle():
    rng = np.random.default_rng(0)
    source = rng.normal(size=(200, 3))
    target = rng.normal(size=(200, 3)) * rng.uniform(0.1, 3.0, (200, 1))
    source[:2] = [1.0, 2.0, 3.0]
    target[:2] = [[2.0, 4.0, 6.0], [-1.0, -2.0, -3.0]]  # parallel, opposite
    r = swing_rotation(source, target)
    a = source / np.linalg.norm(source, axis=-1, keepdims=True)
    b = target / np.linalg.norm(target, axis=-1, keepdims=True)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", r, a), b, atol=1e-12)
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    # the angle of a rotation from its trace: 1 + 2 cos(angle)
    angle = np.arccos(np.clip((np.trace(r, axis1=1, axis2=2) - 1) / 2, -1, 1))
    np.testing.assert_allclose(angle, np.arccos(np.clip(np.sum(a * b, -1), -1, 1)), atol=1e-6)
    # minimal: the axis is the normal of the two directions, so it leaves a x b where it is
    normal = np.cross(a[2:], b[2:])
    np.testing.assert_allclose(np.einsum("nij,nj->ni", r[2:], normal), normal, atol=1e-12)
    np.testing.assert_allclose(r[0], np.eye(3), atol=1e-12)
    assert np.isnan(swing_rotation(np.zeros(3), np.ones(3))).all()
    assert np.isnan(swing_rotation(np.ones(3), np.full(3, np.nan))).all()


def test_euler_zxy_inverts_rz_rx_ry_gimbal_lock_included():
    rng = np.random.default_rng(1)
    angles = np.column_stack([rng.uniform(-179, 179, 100), rng.uniform(-89, 89, 100), rng.uniform(-179, 179, 100)])
    matrices = np.stack([elementary(2, z) @ elementary(0, x) @ elementary(1, y) for z, x, y in angles])
    np.testing.assert_allclose(euler_zxy(matrices), angles, atol=1e-9)
    np.testing.assert_allclose(rotation_zxy(angles), matrices, atol=1e-12)
    for x in (90.0, -90.0):  # a locked frame still gives back its rotation
        locked = elementary(2, 30.0) @ elementary(0, x) @ elementary(1, 40.0)
        z, x_back, y = euler_zxy(locked)
        assert x_back == pytest.approx(x) and y == 0.0
        np.testing.assert_allclose(elementary(2, z) @ elementary(0, x_back), locked, atol=1e-9)


def test_body_axes_are_left_the_up_hint_across_it_and_their_cross_product():
    axes = body_axes(np.array([2.0, 0.0, 0.0]), np.array([0.3, 0.0, 1.0]))
    np.testing.assert_allclose(axes, np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]), atol=1e-12)
    assert np.isnan(body_axes(np.array([1.0, 0.0, 0.0]), np.array([3.0, 0.0, 0.0]))).all()
