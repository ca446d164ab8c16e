"""A synthetic camera: renders the fiducial markers of a simulated hand.

`SyntheticCamera(provider)` is a `FrameSource` whose frames show, through a
pinhole camera above the manipulation plane, the base marker at its fixed
place, the object marker at the object's pose and the four finger markers at
f1..f4 of the RUM row `provider()` returns (a hand of d fingers: its layout's
2d markers f1..f(2d), those on tabs at their offsets from the link points). Put a `MarkerTracker` on it and
the simulator runs through the real tracking pipeline (detection, sub-pixel
corners, pose from pixels), so its errors and failure modes are exercised::

    hand = SimHand("cyl35"); hand.grasp()
    camera = SyntheticCamera(hand.observe, obj="cyl35")
    tracker = MarkerTracker(camera, camera.intrinsics, camera.layout)
    # or, as `--camera synthetic` does: synthetic_pose_source(hand.observe)

`provider` is called from the thread that reads the tracker; it should return
a copy of the current row (a `Hand.observe()` does).

Rendering: each marker (with its printed white margin) is warped into the
image with the homography of its plane, at 2x resolution and area-averaged
down, so edges are anti-aliased as a real sensor sees them; then lens
distortion (when the intrinsics have some) and Gaussian pixel noise. A NaN
in a marker's columns, or its name in `hidden`, leaves it out of the image
(a lost marker). Finger markers are turned along their finger (from the
proximal to the distal marker's point), as they would be on the links. Only
markers are drawn (and the object's outline): not the links, so a finger
hiding a marker of another one (the Model-O's pair, seen along their depth)
is not rendered.
"""

from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np

from handplan.errors import InputError
from handplan.hardware.vision.camera import Frame, Intrinsics, import_cv2, undistort_points
from handplan.hardware.vision.markers import MarkerTracker, checked_layout
from handplan.hardware.vision.marker_layout import MarkerLayout, square_corners, validate_layout
from handplan.layout import MAX_FINGERS, hand_layout
from handplan.objects import get_object

#: a 1280x960 camera with a 1400 px focal length, no distortion
DEFAULT_INTRINSICS = Intrinsics(1400.0, 1400.0, 639.5, 479.5, (), (1280, 960))
#: the point of the hand plane the camera looks at (mm, hand frame) and its distance
DEFAULT_TARGET = (30.0, 65.0)
DEFAULT_DISTANCE = 380.0  # mm

#: the row width of each hand of more than two fingers, and its finger count (a T42 row may carry trailing
#: columns: 13 and up)
_ROW_FINGERS = {hand_layout(d).state_dim: d for d in range(3, MAX_FINGERS + 1)}
_SUPERSAMPLE = 2
_BACKGROUND, _BLACK, _WHITE, _OBJECT_GRAY = 95, 25, 225, 160


def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """(3, 3) rotation from the hand frame to a camera at `eye` looking at `target`
    (camera x right, y down in the image, z forward), `up` pointing up in the image."""
    eye, target, up = (np.asarray(v, dtype=float) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.vstack([x, y, z])


class SyntheticCamera:
    """Renders the markers of `state_provider()` (a (13,) RUM row, or a row of the layout's hand) as a
    grayscale image.

    intrinsics: the virtual camera (default 1280x960, f = 1400 px); its image_size is required.
    layout: marker ids, sizes, heights, offsets and the base marker's place (the tracker's layout; its
        finger count is the hand's).
    distance_mm, target_mm: where the camera looks and from how far (above the plane).
    tilt_deg: the camera tilted about the hand's x axis (0: looking straight down).
    yaw_deg: the camera turned about its viewing axis.
    noise: standard deviation of the pixel noise (grey levels); blur_sigma: optics blur (px).
    obj: an object name or profile to draw under the object marker (cosmetic).
    hidden: marker names ("base", "object", "f1".."f4", or up to f(2d)) never drawn.
    occlusions: faults to inject, (first_frame, frames, names): those markers are left
        out of frames first_frame .. first_frame + frames - 1 (10 frames: 1 s at 10 Hz).
    """

    def __init__(self, state_provider: Callable[[], np.ndarray], intrinsics: Intrinsics | None = None,
                 layout: MarkerLayout | None = None, *, distance_mm: float = DEFAULT_DISTANCE,
                 target_mm=DEFAULT_TARGET, tilt_deg: float = 0.0, yaw_deg: float = 0.0,
                 noise: float = 1.5, blur_sigma: float = 0.0, obj=None, hidden=(), occlusions=(),
                 seed: int | None = 0):
        cv2 = import_cv2()
        self.name = "synthetic camera"
        self.ended = False  # renders as long as the state provider answers
        self.state_provider = state_provider
        self.intrinsics = intrinsics or DEFAULT_INTRINSICS
        if self.intrinsics.image_size is None:
            raise InputError(self.name, "intrinsics", "the synthetic camera needs an image_size")
        self.layout = validate_layout(layout or MarkerLayout())
        marker_names = self.layout.names
        unknown = sorted(set(hidden) - set(marker_names))
        if unknown:
            raise InputError(self.name, "hidden", f"unknown marker {unknown[0]!r}; expected {', '.join(marker_names)}")
        self.hidden = frozenset(hidden)
        self.occlusions = []
        for item in occlusions:
            try:
                first, count, names = item
                names = (names,) if isinstance(names, str) else tuple(names)
                first, count = int(first), int(count)
            except (TypeError, ValueError):
                raise InputError(self.name, "occlusions",
                                 f"expected (first_frame, frames, names), got {item!r}") from None
            bad = sorted(set(names) - set(self.layout.names))
            if bad:
                raise InputError(self.name, "occlusions", f"unknown marker {bad[0]!r}")
            self.occlusions.append((first, count, frozenset(names)))
        self.noise, self.blur_sigma = float(noise), float(blur_sigma)
        self.width, self.height = self.intrinsics.image_size

        tx, ty = target_mm
        tilt = math.radians(tilt_deg)
        eye = np.array([tx, ty - distance_mm * math.sin(tilt), distance_mm * math.cos(tilt)])
        rot = look_at(eye, (tx, ty, 0.0))
        c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
        self.rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ rot  # hand -> camera
        self.eye = eye

        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.layout.dictionary))
        self._cells = dictionary.markerSize + 2  # data bits plus the black border
        self._textures = {name: self._texture(cv2, dictionary, self.layout.spec(name).id) for name in marker_names}
        self._object_outline = None
        if obj is not None:
            profile = obj if hasattr(obj, "outline") else get_object(str(obj))
            self._object_outline = np.asarray(profile.outline, dtype=float)
        rng = np.random.default_rng(seed)
        self._rng = rng
        self._background = self._make_background(rng)
        # a bank of noise larger than the image; each frame takes a random window of it
        self._noise_bank = (rng.standard_normal((self.height + 64, self.width + 64)) * self.noise).astype(np.float32) \
            if self.noise > 0 else None
        self._distortion_map = self._make_distortion_map(cv2) if any(self.intrinsics.distortion) else None
        self._count = 0

    # --- FrameSource --------------------------------------------------------

    def read(self) -> Frame:
        row = np.asarray(self.state_provider(), dtype=float).ravel()
        if row.size < self.layout.width:
            raise InputError(self.name, "state", f"expected a row of at least {self.layout.width} columns "
                                                 f"(x, y, angle and {len(self.layout.fingers)} finger markers), "
                                                 f"got {row.size}")
        other = _ROW_FINGERS.get(row.size)
        if other is not None and other != self.layout.n_fingers:
            raise InputError(self.name, "state", f"a row of a hand of {other} fingers ({row.size} columns); the "
                                                 f"marker layout is of {self.layout.n_fingers}")
        hide = set()
        for first, count, names in self.occlusions:
            if first <= self._count < first + count:
                hide |= names
        frame = Frame(self.render(row, hide), time.monotonic(), self._count, self.name)
        self._count += 1
        return frame

    def close(self) -> None:
        pass

    # --- rendering ----------------------------------------------------------

    def marker_poses(self, row: np.ndarray, hide=()) -> dict[str, tuple[float, float, float]]:
        """Hand-frame (x mm, y mm, angle rad) of every marker visible for `row` (less `hide`)."""
        lay = self.layout
        poses = {"base": tuple(lay.base_pose)}
        x, y, a = row[0], row[1], row[2]
        if np.all(np.isfinite([x, y, a])):
            ox, oy, oa = lay.object_marker
            c, s = math.cos(a), math.sin(a)
            poses["object"] = (x + c * ox - s * oy, y + s * ox + c * oy, a + oa)
        n = len(lay.fingers)
        d_f = n // 2
        marks = row[3:3 + 2 * n].reshape(n, 2) * 1000.0
        for k, name in enumerate(lay.finger_names):
            if not np.all(np.isfinite(marks[k])):
                continue
            finger = k % d_f
            prox, dist = marks[finger], marks[d_f + finger]
            d = dist - prox
            along = math.atan2(d[1], d[0]) - math.pi / 2 if np.all(np.isfinite(d)) and np.hypot(*d) > 1e-6 else 0.0
            dx, dy = lay.fingers[k].offset  # a marker on a tab: its centre is off the link's point
            c, s = math.cos(along), math.sin(along)
            poses[name] = (marks[k, 0] + c * dx - s * dy, marks[k, 1] + s * dx + c * dy, along)
        return {n: p for n, p in poses.items() if n not in self.hidden and n not in hide}

    def project(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) ideal (undistorted) pixel coordinates of (N, 3) hand-frame points (mm)."""
        cam = (self.rotation @ (np.asarray(points, dtype=float) - self.eye).T).T
        k = self.intrinsics
        return np.column_stack([k.fx * cam[:, 0] / cam[:, 2] + k.cx, k.fy * cam[:, 1] / cam[:, 2] + k.cy])

    def render(self, row: np.ndarray, hide=()) -> np.ndarray:
        """(H, W) uint8 image of the markers for one RUM row, leaving out the markers in `hide`."""
        cv2 = import_cv2()
        img = self._background.copy()
        poses = self.marker_poses(row, hide)
        if self._object_outline is not None and "object" in poses and np.all(np.isfinite(row[:3])):
            self._draw_object(cv2, img, row)
        for name, pose in poses.items():
            self._draw_marker(cv2, img, name, pose)
        if self._distortion_map is not None:
            img = cv2.remap(img, *self._distortion_map, cv2.INTER_LINEAR, borderValue=_BACKGROUND)
        if self.blur_sigma > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.blur_sigma)
        if self._noise_bank is not None:
            oy, ox = self._rng.integers(0, 64, size=2)
            noisy = img.astype(np.float32) + self._noise_bank[oy:oy + self.height, ox:ox + self.width]
            img = np.clip(noisy, 0, 255).astype(np.uint8)
        return img

    def _texture(self, cv2, dictionary, marker_id: int) -> np.ndarray:
        """The printed marker with a one-cell white margin, 16 px per cell."""
        ppc = 16
        marker = cv2.aruco.generateImageMarker(dictionary, marker_id, self._cells * ppc, borderBits=1)
        tex = np.where(marker > 127, _WHITE, _BLACK).astype(np.uint8)
        return cv2.copyMakeBorder(tex, ppc, ppc, ppc, ppc, cv2.BORDER_CONSTANT, value=_WHITE)

    def _draw_marker(self, cv2, img: np.ndarray, name: str, pose) -> None:
        spec = self.layout.spec(name)
        x, y, a = pose
        printed = spec.size * (self._cells + 2) / self._cells  # side including the white margin
        c, s = math.cos(a), math.sin(a)
        local = square_corners(printed)
        world = np.column_stack([x + c * local[:, 0] - s * local[:, 1], y + s * local[:, 0] + c * local[:, 1],
                                 np.full(4, spec.height)])
        self._paste(cv2, img, self._textures[name], self.project(world))

    def _paste(self, cv2, img: np.ndarray, texture: np.ndarray, corners_px: np.ndarray) -> None:
        """Warp `texture` so its outer corners land on `corners_px` (TL, TR, BR, BL), anti-aliased."""
        h_img, w_img = img.shape
        x0 = max(int(math.floor(corners_px[:, 0].min())) - 1, 0)
        y0 = max(int(math.floor(corners_px[:, 1].min())) - 1, 0)
        x1 = min(int(math.ceil(corners_px[:, 0].max())) + 2, w_img)
        y1 = min(int(math.ceil(corners_px[:, 1].max())) + 2, h_img)
        if x1 <= x0 or y1 <= y0:
            return  # outside the image
        S = _SUPERSAMPLE
        # pixel centres: 1x pixel u covers S sub-pixels whose centres sit at S·u + (S-1)/2
        dst = corners_px * S + (S - 1) / 2.0 - np.array([S * x0, S * y0])
        th, tw = texture.shape
        src = np.array([[-0.5, -0.5], [tw - 0.5, -0.5], [tw - 0.5, th - 0.5], [-0.5, th - 0.5]])
        H = cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32))
        size = (S * (x1 - x0), S * (y1 - y0))
        tex = cv2.warpPerspective(texture, H, size, flags=cv2.INTER_LINEAR, borderValue=0)
        mask = cv2.warpPerspective(np.full(texture.shape, 255, np.uint8), H, size, flags=cv2.INTER_LINEAR,
                                   borderValue=0)
        small = cv2.resize(tex, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA).astype(np.float32)
        alpha = cv2.resize(mask, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
        roi = img[y0:y1, x0:x1].astype(np.float32)
        # tex was premultiplied by the mask's coverage (black border outside), so: roi·(1-α) + tex
        img[y0:y1, x0:x1] = np.clip(roi * (1.0 - alpha) + small, 0, 255).astype(np.uint8)

    def _draw_object(self, cv2, img: np.ndarray, row: np.ndarray) -> None:
        x, y, a = row[0], row[1], row[2]
        c, s = math.cos(a), math.sin(a)
        o = self._object_outline
        world = np.column_stack([x + c * o[:, 0] - s * o[:, 1], y + s * o[:, 0] + c * o[:, 1],
                                 np.full(len(o), self.layout.object.height)])
        pts = np.round(self.project(world) * 16).astype(np.int32)
        cv2.fillPoly(img, [pts], _OBJECT_GRAY, lineType=cv2.LINE_AA, shift=4)

    def _make_background(self, rng) -> np.ndarray:
        """A flat grey with faint low-frequency shading (uneven light), fixed for the camera's life."""
        cv2 = import_cv2()
        coarse = rng.normal(0.0, 6.0, size=(6, 8)).astype(np.float32)
        shade = cv2.resize(coarse, (self.width, self.height), interpolation=cv2.INTER_CUBIC)
        return np.clip(_BACKGROUND + shade, 0, 255).astype(np.uint8)

    def _make_distortion_map(self, cv2):
        """remap() maps for the lens: each distorted pixel's place in the ideal image."""
        k = self.intrinsics
        xs, ys = np.meshgrid(np.arange(self.width, dtype=np.float32), np.arange(self.height, dtype=np.float32))
        pts = np.stack([xs.ravel(), ys.ravel()], axis=1)
        ideal = undistort_points(pts, k, to_pixels=True).astype(np.float32).reshape(self.height, self.width, 2)
        return ideal[..., 0].copy(), ideal[..., 1].copy()


def synthetic_pose_source(state_provider: Callable[[], np.ndarray], intrinsics: Intrinsics | None = None,
                          layout=None, fingers: int = 2, **options) -> MarkerTracker:
    """A marker tracker over a `SyntheticCamera` rendering `state_provider()` (the emulator's
    state: `handplan.emulator.state.emulator_state_provider(port)`, or a simulated hand's
    `observe`): the sim run through the real tracking pipeline, for a hand of `fingers` fingers (the
    default marker layout of that many). `options` go to the camera (noise, tilt_deg, obj...)."""
    layout = checked_layout(layout, fingers)
    frames = SyntheticCamera(state_provider, intrinsics=intrinsics, layout=layout, **options)
    return MarkerTracker(frames, frames.intrinsics, layout)
