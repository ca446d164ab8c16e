"""A marker's corners to a few hundredths of a pixel: straight lines fitted to its four edges
(`edge_refined_corners`), undistorted by the lens model. Used by `handplan.hardware.vision.markers`.
"""

from __future__ import annotations


import numpy as np

from handplan.hardware.vision.camera import Intrinsics, import_cv2, undistort_points


_MIN_EDGE_CONTRAST = 10.0  # grey levels between the black border and the white margin
_PROFILE_STEP = 0.25  # px between samples across an edge  # grey levels between the black border and the white margin


def edge_refined_corners(image: np.ndarray, quad: np.ndarray, cells: int, intrinsics: Intrinsics) -> np.ndarray | None:
    """A marker's corners from straight lines fitted to its four edges.

    Gradient-based corner refinement (cornerSubPix) is biased by a few tenths of
    a pixel on sharp, rotated corners; an edge is located without bias by the
    centroid of the intensity gradient across it, and a line through tens of
    such points is far steadier than one corner. Edge points are undistorted
    before the fit, so lines are straight even through a distorting lens.

    image: (H, W) uint8; quad: (4, 2) corners from the detector (clockwise in the
    image, starting top-left of the marker); cells: black-square side in cells.
    Returns (4, 2) undistorted normalized coordinates, or None when an edge is
    too short, too faint or partly outside the image (the caller falls back).
    """
    cv2 = import_cv2()
    quad = np.asarray(quad, dtype=np.float64).reshape(4, 2)
    side = np.roll(quad, -1, axis=0) - quad  # side i runs from corner i to corner i+1
    length = np.linalg.norm(side, axis=1)
    if length.min() < 3.0 * cells:
        return None  # under 3 px per cell: too small to fit edges
    d = side / length[:, None]
    normal = np.column_stack([d[:, 1], -d[:, 0]])  # outward: the corners run clockwise in the image
    # half-width of the profile across an edge: inside the black border and the white margin
    half = float(np.clip(0.4 * length.mean() / cells, 1.5, 6.0))
    offsets = np.arange(-half, half + 1e-9, _PROFILE_STEP)
    mids = 0.5 * (offsets[:-1] + offsets[1:])
    # a taper keeps the noise at the profile's far ends (long levers) from pulling the
    # centroid; re-centring the profile on the edge keeps the taper from biasing it
    taper = np.cos(0.5 * np.pi * mids / (half + _PROFILE_STEP)) ** 2
    n_along = int(np.clip(length.min() / 2.0, 6, 40))
    t = np.linspace(0.12, 0.88, n_along)  # keep clear of the corners, where two edges meet
    on_edge = quad[:, None, :] + t[None, :, None] * side[:, None, :]  # (4, N, 2)

    # a float crop around the marker, so interpolated intensities are not rounded
    pad = 2.0 * half + 2.0  # the profile's reach once re-centred
    x0, y0 = np.floor(quad.min(axis=0) - pad).astype(int)
    x1, y1 = np.ceil(quad.max(axis=0) + pad).astype(int) + 1
    h, w = image.shape[:2]
    if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
        return None
    crop = image[y0:y1, x0:x1].astype(np.float32)

    shift = np.zeros((4, n_along))
    good = np.zeros((4, n_along), dtype=bool)
    for _ in range(3):  # locate, re-centre the profile on the edge, locate again
        centre = on_edge + shift[..., None] * normal[:, None, :]
        pts = centre[:, :, None, :] + offsets[None, None, :, None] * normal[:, None, None, :]
        mapx = (pts[..., 0] - x0).reshape(4 * n_along, -1).astype(np.float32)
        mapy = (pts[..., 1] - y0).reshape(4 * n_along, -1).astype(np.float32)
        prof = cv2.remap(crop, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        # dark inside -> bright outside; the centroid of the signed gradient is exact for a
        # symmetric blur, and noise on the flat parts adds zero on average (a threshold would bias)
        grad = np.diff(prof.reshape(4, n_along, -1).astype(np.float64), axis=2) * taper
        total = grad.sum(axis=2)
        good = total > _MIN_EDGE_CONTRAST
        shift = shift + np.where(good, (grad * mids).sum(axis=2) / np.where(good, total, 1.0), 0.0)
    good &= np.abs(shift) < half
    if np.any(good.sum(axis=1) < 4):
        return None

    points = on_edge + shift[..., None] * normal[:, None, :]
    flat = np.vstack([points[i][good[i]] for i in range(4)] + [quad])
    rays = undistort_points(flat, intrinsics)
    bounds = np.concatenate([[0], np.cumsum(good.sum(axis=1))])
    lines = np.empty((4, 3))
    for i in range(4):
        ray = rays[bounds[i]:bounds[i + 1]]
        mean = ray.mean(axis=0)
        _, _, vt = np.linalg.svd(ray - mean, full_matrices=False)
        nrm = vt[1]  # the line's normal: the direction of least spread
        lines[i] = (nrm[0], nrm[1], -nrm @ mean)
    # corner i joins side i-1 and side i: the cross product of the two lines
    prev = np.roll(lines, 1, axis=0)
    hom = np.column_stack([prev[:, 1] * lines[:, 2] - prev[:, 2] * lines[:, 1],
                           prev[:, 2] * lines[:, 0] - prev[:, 0] * lines[:, 2],
                           prev[:, 0] * lines[:, 1] - prev[:, 1] * lines[:, 0]])
    if np.any(np.abs(hom[:, 2]) < 1e-12):
        return None
    corners = hom[:, :2] / hom[:, 2:3]
    # sanity: the fitted corners must stay near the detector's
    coarse = rays[-4:]
    tolerance = 2.0 / intrinsics.fx * max(1.0, length.mean() / (4 * cells))
    if np.max(np.linalg.norm(corners - coarse, axis=1)) > tolerance:
        return None
    return corners
