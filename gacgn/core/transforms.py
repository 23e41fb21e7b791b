"""Rigid transforms as 4x4 homogeneous float64 matrices, T_parent_child, metres."""

from __future__ import annotations

import numpy as np

from gacgn.core.errors import InvalidInput

RIGID_TOLERANCE = 1e-4
"""Largest allowed deviation of R^T R from I, of det R from 1 and of the bottom row from 0 0 0 1."""


def check_rigid(T: np.ndarray, field: str, tol: float = RIGID_TOLERANCE) -> np.ndarray:
    """Validate a (4, 4) rigid transform; return it as float64. Raises InvalidInput naming `field`."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise InvalidInput(field, f"must be (4, 4), got {T.shape}", "BAD_SHAPE")
    if not np.isfinite(T).all():
        raise InvalidInput(field, "contains NaN or inf", "NON_FINITE")
    bottom = T[3]
    if np.abs(bottom - np.array([0.0, 0.0, 0.0, 1.0])).max() > tol:
        raise InvalidInput(field, f"bottom row must be 0 0 0 1, got {bottom.tolist()}", "NOT_RIGID")
    R = T[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > tol:
        raise InvalidInput(field, f"rotation is not orthonormal (max |R^T R - I| = {err:.3g})", "NOT_RIGID")
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > tol:
        raise InvalidInput(field, f"rotation determinant is {det:.6g}, must be +1 (no reflection)", "NOT_RIGID")
    return T


def check_rigid_batch(T: np.ndarray, field: str, tol: float = RIGID_TOLERANCE) -> np.ndarray:
    """Validate (K, 4, 4) rigid transforms; return float64. The error names the first bad index."""
    T = np.asarray(T, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise InvalidInput(field, f"must be (K, 4, 4), got {T.shape}", "BAD_SHAPE")
    if not np.isfinite(T).all():
        raise InvalidInput(field, "contains NaN or inf", "NON_FINITE")
    R = T[:, :3, :3]
    ortho = np.abs(np.einsum("kji,kjl->kil", R, R) - np.eye(3)).max(axis=(1, 2))
    bottom = np.abs(T[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    det = np.linalg.det(R) if len(T) else np.ones(0)
    bad = np.flatnonzero((ortho > tol) | (bottom > tol) | (np.abs(det - 1.0) > tol))
    if bad.size:
        i = int(bad[0])
        check_rigid(T[i], f"{field}[{i}]", tol)
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transform(s), shape (..., 4, 4)."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def transform_points(T_a_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Express (N, 3) points given in frame b in frame a. Keeps the dtype of points_b."""
    T_a_b = np.asarray(T_a_b)
    out = points_b @ T_a_b[:3, :3].T.astype(points_b.dtype) + T_a_b[:3, 3].astype(points_b.dtype)
    return out


def frames_from_axes(origins: np.ndarray, x_axes: np.ndarray, z_axes: np.ndarray) -> np.ndarray:
    """Build (K, 4, 4) transforms with R = [x, z cross x, z] and translation `origins`.

    origins, x_axes, z_axes: (K, 3); x and z must be unit length and orthogonal.
    """
    K = len(origins)
    T = np.zeros((K, 4, 4), dtype=np.float64)
    T[:, :3, 0] = x_axes
    T[:, :3, 1] = np.cross(z_axes, x_axes)
    T[:, :3, 2] = z_axes
    T[:, :3, 3] = origins
    T[:, 3, 3] = 1.0
    return T


def translation(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> np.ndarray:
    """A pure translation, (4, 4)."""
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def orthonormal_basis(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors u, w (each (K, 3)) with (u, w, v) a right-handed orthonormal frame for unit v (K, 3)."""
    v = np.asarray(v, dtype=np.float64)
    helper = np.where(np.abs(v[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    u = np.cross(v, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    w = np.cross(v, u)
    return u, w


def approach_directions(baselines: np.ndarray, num_bins: int, helper: np.ndarray | None = None) -> np.ndarray:
    """(P, K, 3) unit approach vectors a_k around each unit baseline (P, 3).

    The bins start at u = normalize(b x helper) (v = b x u), with helper (3,) swapped for another axis
    where b is nearly parallel to it; without a helper, (u, v) = orthonormal_basis(b). Either way
    u(-b) = -u(b) and v(-b) = v(b), so bin k of b is bin (K/2 - k) mod K of -b.
    """
    if helper is None:
        u, v = orthonormal_basis(baselines)
    else:
        helper = np.asarray(helper, dtype=np.float64)
        alt = np.roll(helper, 1)
        h = np.where(np.abs(baselines @ helper)[:, None] < 0.9, helper[None], alt[None])
        u = np.cross(baselines, h)
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        v = np.cross(baselines, u)
    theta = 2.0 * np.pi * np.arange(num_bins) / num_bins
    return np.cos(theta)[None, :, None] * u[:, None, :] + np.sin(theta)[None, :, None] * v[:, None, :]


def pose_from_pq(position, quat_xyzw) -> np.ndarray:
    """(4, 4) pose from a position (3,) m and a unit quaternion (4,) in x, y, z, w order (PyBullet's)."""
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(quat_xyzw).as_matrix()
    T[:3, 3] = position
    return T


def pq_from_pose(T: np.ndarray) -> tuple[list[float], list[float]]:
    """(position (3,) m, quaternion x, y, z, w) of a (4, 4) pose, as PyBullet takes them."""
    from scipy.spatial.transform import Rotation

    return np.asarray(T)[:3, 3].tolist(), Rotation.from_matrix(np.asarray(T)[:3, :3]).as_quat().tolist()
