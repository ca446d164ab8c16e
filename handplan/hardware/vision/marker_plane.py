"""Marker poses on their planes: a marker's in-plane pose from its corner rays (`pose_on_plane`),
and the camera pose and every marker's in-plane pose fitted to all corners at once
(`fit_marker_plane`, Gauss-Newton). Used by `handplan.hardware.vision.markers`.
"""

from __future__ import annotations

import math

import numpy as np

from handplan.hardware.vision.camera import import_cv2
from handplan.hardware.vision.marker_layout import MarkerSpec, square_corners


def pose_on_plane(corners: np.ndarray, spec: MarkerSpec, rot: np.ndarray, tvec: np.ndarray):
    """(x mm, y mm, angle rad) of a marker in the base marker's frame, from its corner rays
    (normalized coordinates) cut with the marker's plane z = height; None if degenerate."""
    origin = -rot.T @ tvec  # the camera centre in the base marker's frame
    dirs = (rot.T @ np.hstack([corners, np.ones((4, 1))]).T).T
    if np.any(np.abs(dirs[:, 2]) < 1e-9):
        return None  # rays parallel to the plane
    s = (spec.height - origin[2]) / dirs[:, 2]
    if np.any(s <= 0):
        return None  # the plane is behind the camera
    pts = origin[:2] + s[:, None] * dirs[:, :2]
    centre = pts.mean(axis=0)
    ideal = square_corners(spec.size)
    rel = pts - centre
    # least-squares rotation taking the ideal square onto the measured corners
    angle = math.atan2(float(np.sum(ideal[:, 0] * rel[:, 1] - ideal[:, 1] * rel[:, 0])),
                       float(np.sum(ideal[:, 0] * rel[:, 0] + ideal[:, 1] * rel[:, 1])))
    return float(centre[0]), float(centre[1]), angle


def _rotation(rvec: np.ndarray) -> np.ndarray:
    """Rodrigues vector -> rotation matrix."""
    theta = float(np.linalg.norm(rvec))
    if theta < 1e-12:
        return np.eye(3)
    kx = _skew(np.asarray(rvec, dtype=float) / theta)
    return np.eye(3) + math.sin(theta) * kx + (1.0 - math.cos(theta)) * (kx @ kx)


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def fit_marker_plane(rays: dict[str, np.ndarray], specs: dict[str, MarkerSpec], rvec: np.ndarray,
                     tvec: np.ndarray, planar: dict[str, tuple[float, float, float]], focal_px: float,
                     max_misfit_px: float = 1.5):
    """Least-squares fit of the camera pose relative to the base marker and of every other
    marker's in-plane pose, to all corner rays at once (Gauss-Newton, analytic Jacobian).

    rays: (4, 2) normalized corners per marker name, "base" included; planar: starting
    (x, y, angle) per other marker in the base frame; focal_px: the camera's focal length,
    to judge misfits in pixels; max_misfit_px: the worst corner error a marker may have.
    Returns (rvec, tvec, planar, misfits): markers whose corners do not fit (occluded,
    misdetected, wrong size or height) are left out of the fit, worst first, and named.
    """
    planar = dict(planar)
    misfits: list[str] = []
    rot0, t0 = _rotation(np.asarray(rvec, dtype=float)), np.asarray(tvec, dtype=float)
    while planar:
        names = list(planar)
        rot, t, poses, err = _gauss_newton(rays, specs, names, rot0, t0, np.array([planar[n] for n in names]))
        worst = int(np.argmax(err[1:]))
        if err[1 + worst] * focal_px > max_misfit_px:
            misfits.append(names[worst])
            del planar[names[worst]]
            continue
        rvec_out = _rotation_vector(rot)
        return rvec_out, t, {n: tuple(poses[k]) for k, n in enumerate(names)}, misfits
    return np.asarray(rvec, dtype=float), t0, planar, misfits


def _rotation_vector(rot: np.ndarray) -> np.ndarray:
    cv2 = import_cv2()
    return cv2.Rodrigues(rot)[0].ravel()


def _gauss_newton(rays, specs, names, rot, t, poses, iterations: int = 10):
    """The joint fit's solver: weighted Gauss-Newton with step halving. Rotation updates are
    multiplicative (rot·exp[δ]), so the Jacobian of a camera-frame point rot·X + t in δ is
    -rot·[X]x.

    Returns rot, t, poses (M, 3) and each marker's worst corner error (normalized units)."""
    base_local = square_corners(specs["base"].size)
    local = np.stack([square_corners(specs[n].size) for n in names])  # (M, 4, 2)
    heights = np.repeat([specs[n].height for n in names], 4)
    measured = np.vstack([rays["base"]] + [rays[n] for n in names])
    # a pixel of corner error says less about the shared plane on a small marker (its scale
    # and foreshortening are what fix the tilt), so corners count in proportion to marker size
    weight = np.repeat([1.0] + [specs[n].size / specs["base"].size for n in names], 4)
    m = len(names)
    n_pts = 4 * (m + 1)
    owner = np.repeat(np.arange(m), 4)  # marker index of each non-base point

    def model(rot, t, poses):
        c, s = np.cos(poses[:, 2:3]), np.sin(poses[:, 2:3])
        lx, ly = local[..., 0], local[..., 1]
        x = (poses[:, 0:1] + c * lx - s * ly).ravel()
        y = (poses[:, 1:2] + s * lx + c * ly).ravel()
        pts = np.vstack([np.column_stack([base_local, np.zeros(4)]), np.column_stack([x, y, heights])])
        d_angle = np.column_stack([(-s * lx - c * ly).ravel(), (c * lx - s * ly).ravel(), np.zeros(4 * m)])
        cam = pts @ rot.T + t
        return pts, cam, d_angle

    def cost_of(cam):
        r = cam[:, :2] / cam[:, 2:3] - measured
        return r, float(np.sum((r * weight[:, None]) ** 2))

    pts, cam, d_angle = model(rot, t, poses)
    r, cost = cost_of(cam)
    for _ in range(iterations):
        z = cam[:, 2]
        du = np.zeros((n_pts, 2, 3))  # d(projection)/d(camera point)
        du[:, 0, 0] = du[:, 1, 1] = 1.0 / z
        du[:, 0, 2] = -cam[:, 0] / z ** 2
        du[:, 1, 2] = -cam[:, 1] / z ** 2
        jac = np.zeros((n_pts, 2, 6 + 3 * m))
        skew = np.zeros((n_pts, 3, 3))
        skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -pts[:, 2], pts[:, 1], -pts[:, 0]
        skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = pts[:, 2], -pts[:, 1], pts[:, 0]
        jac[:, :, 0:3] = du @ (-rot @ skew)
        jac[:, :, 3:6] = du
        marker_du = du[4:] @ rot  # (4m, 2, 3): d(projection)/d(base-frame point)
        rows = np.arange(4, n_pts)
        cols = 6 + 3 * owner
        jac[rows, :, cols] = marker_du[:, :, 0]
        jac[rows, :, cols + 1] = marker_du[:, :, 1]
        jac[rows, :, cols + 2] = np.einsum("nij,nj->ni", marker_du, d_angle)
        step = np.linalg.lstsq((jac * weight[:, None, None]).reshape(2 * n_pts, -1), -(r * weight[:, None]).ravel(),
                               rcond=None)[0]
        for _halving in range(8):  # shorten the step until the cost drops
            new_rot = rot @ _rotation(step[:3])
            new_t, new_poses = t + step[3:6], poses + step[6:].reshape(m, 3)
            new_pts, new_cam, new_d = model(new_rot, new_t, new_poses)
            if np.all(new_cam[:, 2] > 0):
                new_r, new_cost = cost_of(new_cam)
                if new_cost <= cost:
                    break
            step = step / 2.0
        else:
            break
        converged = np.max(np.abs(step[3:])) < 1e-6 and np.max(np.abs(step[:3])) < 1e-9
        rot, t, poses, pts, cam, d_angle, r, cost = new_rot, new_t, new_poses, new_pts, new_cam, new_d, new_r, new_cost
        if converged:
            break
    err = np.linalg.norm(r.reshape(-1, 4, 2), axis=2).max(axis=1)
    return rot, t, poses, err
