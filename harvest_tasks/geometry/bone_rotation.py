"""Rotations that aim bones, over numpy arrays with any leading batch dims: the minimal swing that
takes one direction onto another, the orthonormal body axes from a leftward and an up direction,
and Euler angles in the ZXY order of most BVH files (R = Rz(z) Rx(x) Ry(y), intrinsic, degrees).
Used by the BVH export (harvest_tasks/products/exports/bvh.py); geometry/rotation.py holds the
Rodrigues vectors of the cameras (torch)."""

from __future__ import annotations

import numpy as np

EPSILON = 1e-9  # world units: a shorter vector has no direction


def unit(vectors: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3) unit vectors; NaN where a vector is shorter than EPSILON."""
    norm = np.linalg.norm(vectors, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(norm > EPSILON, vectors / norm, np.nan)


def axis_angle_matrix(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rodrigues: (..., 3) unit axes and (...) angles in radians -> (..., 3, 3) rotation matrices."""
    x, y, z = np.moveaxis(axis, -1, 0)
    zero = np.zeros_like(x)
    cross = np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)], -2)
    sine, cosine = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    return np.eye(3) + sine * cross + (1 - cosine) * (cross @ cross)


def swing_rotation(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(..., 3) source and target directions (any nonzero length) -> (..., 3, 3) the smallest
    rotation taking the source direction onto the target's: about source x target by the angle
    between them (opposite directions: a half turn about an axis perpendicular to the source).
    NaN where either direction is missing or zero."""
    a, b = unit(np.asarray(source, float)), unit(np.asarray(target, float))
    a, b = np.broadcast_arrays(a, b)
    normal = np.cross(a, b)
    sine = np.linalg.norm(normal, axis=-1)
    angle = np.arctan2(sine, np.sum(a * b, -1))
    # for (anti)parallel directions any axis perpendicular to the source: the least aligned basis axis
    basis = np.eye(3)[np.argmin(np.abs(np.nan_to_num(a)), axis=-1)]
    perpendicular = unit(np.cross(a, basis))
    axis = np.where((sine > EPSILON)[..., None], normal / np.maximum(sine, EPSILON)[..., None], perpendicular)
    return axis_angle_matrix(axis, angle)


def rotation_zxy(degrees: np.ndarray) -> np.ndarray:
    """(..., 3) Euler angles (z, x, y) in degrees -> (..., 3, 3) R = Rz(z) Rx(x) Ry(y)."""
    z, x, y = np.moveaxis(np.radians(degrees), -1, 0)
    return (axis_angle_matrix(np.array([0.0, 0.0, 1.0]), z) @ axis_angle_matrix(np.array([1.0, 0.0, 0.0]), x)
            @ axis_angle_matrix(np.array([0.0, 1.0, 0.0]), y))


def euler_zxy(rotation: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 3) Euler angles (z, x, y) in degrees with
    R = Rz(z) Rx(x) Ry(y), x in [-90, 90]; at x = +-90 (gimbal lock) y = 0 and z takes the turn."""
    r = np.asarray(rotation, float)
    x = np.arcsin(np.clip(r[..., 2, 1], -1.0, 1.0))
    locked = np.abs(np.cos(x)) < 1e-9
    y = np.where(locked, 0.0, np.arctan2(-r[..., 2, 0], r[..., 2, 2]))
    z = np.where(locked, np.arctan2(r[..., 1, 0], r[..., 0, 0]), np.arctan2(-r[..., 0, 1], r[..., 1, 1]))
    return np.degrees(np.stack([z, x, y], -1))


def body_axes(left: np.ndarray, up_hint: np.ndarray) -> np.ndarray:
    """(..., 3) a leftward direction and a rough up direction -> (..., 3, 3) whose columns are the
    orthonormal right-handed body axes (left, up, forward): up is the hint's component across
    `left`, forward = left x up. NaN where `left` is zero or the hint is parallel to it."""
    x = unit(left)
    y = unit(up_hint - np.sum(up_hint * x, -1, keepdims=True) * x)
    axes = np.stack([x, y, np.cross(x, y)], -1)
    return np.where(np.isfinite(axes).all((-1, -2), keepdims=True), axes, np.nan)
