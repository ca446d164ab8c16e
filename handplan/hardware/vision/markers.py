"""Object and finger pose from ArUco fiducial markers: a `PoseSource` for the real hand.

The markers (dictionary DICT_4X4_50 unless the layout says otherwise):

| marker | default id | default size | placed on                                  |
|--------|-----------:|-------------:|--------------------------------------------|
| base   | 0          | 40 mm        | the hand's base plate; defines the hand frame |
| object | 1          | 20 mm        | the object's top face, centred, unrotated  |
| f1..f4 | 2, 3, 4, 5 | 12 mm        | -x proximal, +x proximal, -x distal, +x distal link |

A hand of d fingers has f1..f(2d) (ids 2..2d+1), the proximal links' then the
distal links'; the Model-O's back finger carries its markers on tabs, offset
from the points its columns report (`handplan.hardware.vision.marker_layout`).

Sizes are the side of the black square (the printed white margin around it is
not counted). Every marker lies in a plane parallel to the base marker's, at
its own `height` above it (towards the camera; default 0 mm).

Per frame:

1. detect the markers (OpenCV ArUco, sub-pixel corners);
2. refine each marker's corners by fitting straight lines to its four edges
   (`marker_edges.edge_refined_corners`: a few hundredths of a pixel, where corner-based
   refinement is off by tenths on turned markers), undistorted by the lens model;
3. start from the base marker's pose (`solvePnP`, IPPE for squares) and cut the
   rays through every other marker's corners with that marker's plane;
4. fit the camera pose and every marker's in-plane pose (x, y, angle) to all
   corners at once (`marker_plane.fit_marker_plane`). A lone square fixes its own tilt
   poorly when seen head-on, which would shift far markers by a millimetre;
   the spread of all markers fixes it well. A marker that does not fit the
   others (partly hidden, wrong size or height) is left out and reported.

`base_pose` then places the base marker in the hand frame:
hand = Rot(base_angle)·p + (base_x, base_y).

Output, columns 0..10 of the RUM layout: object x, y (mm), angle (rad), then
f1x..f4y (m) (a hand of d fingers: columns 0..4d+2, f1x..f(2d)y; a marker on
a tab reports its link's point, its offset taken off). A marker not seen is NaN in its columns; so is a marker that
moved more than its jump threshold since the previous frame (it is trusted
again when the next frame agrees). The reading is invalid when the base or the
object marker is lost or any marker jumped; a lost finger marker alone only
clears its `fingers_seen` flag.

The marker layout (ids, sizes, heights, where the hand frame sits) and its
YAML file: `handplan.hardware.vision.marker_layout`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from handplan.errors import HandplanError, InputError
from handplan.hardware.vision.camera import (FrameSource, Intrinsics, import_cv2, load_intrinsics, open_camera,
                                     to_gray, undistort_points)
from handplan.hardware.vision.marker_edges import edge_refined_corners
from handplan.hardware.vision.marker_layout import (MarkerLayout, aruco_dictionary,
                                            load_marker_layout, square_corners, validate_layout)
from handplan.hardware.vision.marker_plane import fit_marker_plane, pose_on_plane
from handplan.hardware.vision.pose import PoseReading
from handplan.layout import wrap_angle


@dataclass
class MarkerPose:
    """One marker in the hand frame."""

    x: float  # mm
    y: float  # mm
    angle: float  # rad, the marker's x axis


@dataclass
class Detection:
    """What one frame showed, before jump checks: hand-frame poses of the markers seen."""

    poses: dict[str, MarkerPose] = field(default_factory=dict)
    #: camera-frame position (mm) of the base marker, for the base jump check
    base_in_camera: np.ndarray | None = None
    #: why a marker that was in view was left out, by marker name
    problems: dict[str, str] = field(default_factory=dict)


class MarkerTracker:
    """A `PoseSource`: markers in camera frames -> columns 0..10 of the RUM row (0..`width`-1 for a layout of
    more fingers).

    Typical use::

        tracker = MarkerTracker(open_camera("0"), load_intrinsics("cam.yaml"))
        tracker.wait_for_markers(timeout=5.0)     # one-line error if never seen
        reading = tracker.read()                   # PoseReading, once per control tick
    """

    def __init__(self, frames: FrameSource, intrinsics: Intrinsics, layout: MarkerLayout | None = None):
        cv2 = import_cv2()
        self.frames = frames
        self.intrinsics = intrinsics
        self.layout = validate_layout(layout or MarkerLayout())
        params = cv2.aruco.DetectorParameters()
        # sub-pixel corners as the start for the edge fit (edge_refined_corners), which sets the accuracy
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        dictionary = aruco_dictionary(self.layout.dictionary)
        self._detector = cv2.aruco.ArucoDetector(dictionary, params)
        self._cells = dictionary.markerSize + 2  # data bits plus the black border, per side
        self._name_of = {spec_id: name for name, spec_id in self.layout.ids().items()}
        self._base_obj = np.hstack([square_corners(self.layout.base.size), np.zeros((4, 1))])
        self._last: dict[str, np.ndarray] = {}  # newest raw measurement per marker, for jump checks
        self._last_base: np.ndarray | None = None
        #: the newest frame read (for logging or display), None before the first
        self.last_frame = None
        #: True once the frames ended for good (a recording's end, an unplugged camera)
        self.exhausted = False
        #: names of the markers detected in the newest frame (jumped ones included)
        self.last_seen: set[str] = set()
        #: capture time of the first of the current run of invalid readings; None while valid
        self.invalid_since: float | None = None

    @property
    def width(self) -> int:
        """The row columns a reading fills (11 for the T42's markers)."""
        return self.layout.width

    def reset(self) -> None:
        """Forget the jump history (a new episode, a re-grasp, after a long pause)."""
        self._last.clear()
        self._last_base = None
        self.invalid_since = None

    # --- PoseSource ---------------------------------------------------------

    def read(self) -> PoseReading:
        frame = self.frames.read()
        if frame is None:
            self.exhausted = bool(getattr(self.frames, "ended", True))
            self.last_seen = set()
            why = "no more frames" if self.exhausted else "no new frame (camera stalled?)"
            return self._track_validity(_empty_reading(f"{self.frames.name}: {why}", time.monotonic(),
                                                       len(self.layout.fingers)))
        self.last_frame = frame
        return self.measure(frame.image, frame.stamp)

    def invalid_for(self, now: float | None = None) -> float:
        """Seconds since the readings turned invalid (0 while they are valid): a runner
        pauses on a short dropout and stops on a long one."""
        if self.invalid_since is None:
            return 0.0
        return (time.monotonic() if now is None else now) - self.invalid_since

    def _track_validity(self, reading: PoseReading) -> PoseReading:
        if reading.valid:
            self.invalid_since = None
        elif self.invalid_since is None:
            self.invalid_since = reading.stamp
        return reading

    def close(self) -> None:
        self.frames.close()

    def __enter__(self) -> "MarkerTracker":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- checks before a run ------------------------------------------------

    def wait_for_markers(self, timeout: float = 5.0, require_fingers: bool = False) -> PoseReading:
        """Read frames until the base and object markers (and the finger markers, if
        required) are all seen in one frame; returns that reading.

        Raises a one-line `InputError` naming the markers never seen when `timeout`
        seconds pass or a recording ends first. Call it before anything moves.
        """
        required = ["base", "object"] + (list(self.layout.finger_names) if require_fingers else [])
        ever_seen: set[str] = set()
        deadline = time.monotonic() + timeout
        frames = 0
        while True:
            frame = self.frames.read()
            if frame is not None:
                self.last_frame = frame
                frames += 1
                reading = self.measure(frame.image, frame.stamp)
                ever_seen |= self.last_seen
                if all(name in self.last_seen for name in required):
                    return reading
            elif getattr(self.frames, "ended", True):
                self.exhausted = True
                break
            if time.monotonic() >= deadline:
                break
        missing = [n for n in required if n not in ever_seen]
        ids = self.layout.ids()
        if frames == 0:
            problem = "gave no frame"
        elif missing:
            named = ", ".join(f"{n} (id {ids[n]})" for n in missing)
            problem = (f"never saw the {named} marker{'s' if len(missing) > 1 else ''} of {self.layout.dictionary} "
                       f"in {frames} frame{'s' if frames > 1 else ''}; check the view, lighting and ids")
        else:
            absent = [n for n in required if n not in self.last_seen]
            problem = (f"never saw the required markers in one frame ({', '.join(absent)} missing "
                       f"in the last of {frames}); check for occlusion")
        raise InputError(self.frames.name, "markers", problem)

    # --- one image ----------------------------------------------------------

    def measure(self, image: np.ndarray, stamp: float = 0.0) -> PoseReading:
        """The reading from one image (updates the jump history)."""
        if image.ndim != 2 or image.dtype != np.uint8:
            image = to_gray(image)
        size = self.intrinsics.image_size
        if size is not None and (image.shape[1], image.shape[0]) != tuple(size):
            raise InputError(self.frames.name, "image size",
                             f"frames are {image.shape[1]}x{image.shape[0]} but the intrinsics are for "
                             f"{size[0]}x{size[1]}")
        det = self.detect(image)
        self.last_seen = set(det.poses)
        ids = self.layout.ids()

        def lost(name: str) -> str:
            return det.problems.get(name, f"{name} marker (id {ids[name]}) lost")

        n_marks = len(self.layout.fingers)
        if "base" not in det.poses:
            self._last_base = None
            return self._track_validity(_empty_reading(lost("base"), stamp, n_marks))
        last_base, self._last_base = self._last_base, det.base_in_camera
        if last_base is not None:
            moved = float(np.linalg.norm(det.base_in_camera - last_base))
            if moved > self.layout.max_base_jump_mm:
                # a bumped camera or a misdetection: every pose of this frame is suspect
                reason = f"base marker jumped {moved:.1f} mm (camera moved?)"
                return self._track_validity(_empty_reading(reason, stamp, n_marks))

        values = np.full(self.layout.width, np.nan)
        seen = np.zeros(n_marks, dtype=bool)
        problems: list[str] = []  # what makes this reading invalid
        obj = self._object_pose(det.poses.get("object"))
        if obj is None:
            problems.append(lost("object"))
        elif not self._jumped("object", obj, problems):
            values[0:3] = obj
        for k, name in enumerate(self.layout.finger_names):
            pose = det.poses.get(name)
            if pose is None:
                continue  # a lost finger marker: NaN, and fingers_seen says so
            xy = np.array([pose.x, pose.y])
            dx, dy = self.layout.fingers[k].offset
            if dx or dy:  # a marker on a tab: the link's point is the offset back from its centre
                c, s = math.cos(pose.angle), math.sin(pose.angle)
                xy = xy - (c * dx - s * dy, s * dx + c * dy)
            if not self._jumped(name, xy, problems):
                values[3 + 2 * k: 5 + 2 * k] = xy / 1000.0
                seen[k] = True
        return self._track_validity(PoseReading(values, not problems, "; ".join(problems) or None, stamp, seen))

    def _object_pose(self, marker: MarkerPose | None) -> np.ndarray | None:
        if marker is None:
            return None
        ox, oy, oa = self.layout.object_marker
        angle = marker.angle - oa
        c, s = math.cos(angle), math.sin(angle)
        # the marker sits at (ox, oy) in the object frame: step back to the object's centre
        return np.array([marker.x - (c * ox - s * oy), marker.y - (s * ox + c * oy), float(wrap_angle(angle))])

    def _jumped(self, name: str, value: np.ndarray, problems: list[str]) -> bool:
        """Compare with the previous measurement of this marker; remember this one."""
        last = self._last.get(name)
        self._last[name] = value
        if last is None:
            return False
        dist = float(np.hypot(*(value[:2] - last[:2])))
        if dist > self.layout.max_jump_mm:
            problems.append(f"{name} marker jumped {dist:.1f} mm")
            return True
        if value.size > 2:
            turn = abs(float(wrap_angle(value[2] - last[2])))
            if turn > self.layout.max_jump_rad:
                problems.append(f"{name} marker turned {math.degrees(turn):.0f} deg in one frame")
                return True
        return False

    def detect(self, image: np.ndarray) -> Detection:
        """Markers in one image, as hand-frame poses (no jump checks, no history)."""
        cv2 = import_cv2()
        corners, ids, _ = self._detector.detectMarkers(image)
        det = Detection()
        found: dict[str, list[np.ndarray]] = {}
        for quad, marker_id in zip(corners, [] if ids is None else ids.ravel()):
            name = self._name_of.get(int(marker_id))
            if name is not None:
                found.setdefault(name, []).append(quad.reshape(4, 2).astype(np.float64))
        for name, quads in list(found.items()):
            if len(quads) > 1:  # a reflection or a second print: which one is real is unknown
                det.problems[name] = f"{name} marker (id {self.layout.spec(name).id}) seen {len(quads)} times"
                del found[name]
        if "base" not in found:
            return det
        rays = {name: self._refine(image, quads[0]) for name, quads in found.items()}
        ok, rvec, tvec = cv2.solvePnP(self._base_obj, rays["base"], np.eye(3), None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        if not ok:
            det.problems["base"] = "base marker pose not found"
            return det
        rot, _ = cv2.Rodrigues(rvec)
        specs = {name: self.layout.spec(name) for name in rays}
        planar = {}
        for name, corners in rays.items():
            if name != "base":
                pose = pose_on_plane(corners, specs[name], rot, tvec.ravel())
                if pose is not None:
                    planar[name] = pose
        if planar:
            # one fit of the base plane and every marker on it: a lone square fixes its
            # tilt poorly when seen head-on, the spread of all markers fixes it well
            rvec, tvec, planar, misfits = fit_marker_plane(
                rays, specs, rvec.ravel(), tvec.ravel(), planar, self.intrinsics.fx,
                self.layout.max_misfit_px)
            for name in misfits:
                det.problems[name] = (f"{name} marker does not fit the others (partly hidden, "
                                      f"or its size or height in the marker layout is wrong?)")
        bx, by, ba = self.layout.base_pose
        cb, sb = math.cos(ba), math.sin(ba)
        to_hand = np.array([[cb, -sb], [sb, cb]])
        det.base_in_camera = np.asarray(tvec, dtype=float).ravel().copy()
        det.poses["base"] = MarkerPose(bx, by, ba)
        for name, (px, py, pa) in planar.items():
            hx, hy = to_hand @ (px, py) + (bx, by)
            det.poses[name] = MarkerPose(float(hx), float(hy), float(wrap_angle(pa + ba)))
        return det

    def _refine(self, image: np.ndarray, quad: np.ndarray) -> np.ndarray:
        """(4, 2) corners as undistorted normalized image coordinates (rays z = 1)."""
        refined = edge_refined_corners(image, quad, self._cells, self.intrinsics)
        return refined if refined is not None else undistort_points(quad, self.intrinsics)


def _empty_reading(reason: str, stamp: float, markers: int = 4) -> PoseReading:
    return PoseReading(np.full(3 + 2 * markers, np.nan), False, reason, stamp, np.zeros(markers, dtype=bool))


def open_pose_source(camera: str | int, intrinsics: str | Path | Intrinsics | None = None,
                     layout: str | Path | MarkerLayout | None = None, fingers: int = 2) -> MarkerTracker:
    """A marker tracker over the camera a `--camera` value names: a device index ("0"), a video
    file or an image folder, with its `intrinsics` (a file or an `Intrinsics`), for a hand of `fingers`
    fingers (the default layout of that many). The emulator's synthetic camera is
    `handplan.emulator.camera.synthetic_pose_source`."""
    layout = checked_layout(layout, fingers)
    if isinstance(intrinsics, (str, Path)):
        intrinsics = load_intrinsics(intrinsics)
    if isinstance(camera, str) and camera.strip().lower() == "synthetic":
        raise InputError("camera", None, "the synthetic camera renders the emulator's simulated state: "
                                         "open it with handplan.emulator.camera.synthetic_pose_source")
    if intrinsics is None:
        raise InputError("intrinsics", None,
                         "a real camera or recording needs its intrinsics file (fx, fy, cx, cy, distortion)")
    frames = open_camera(camera)
    try:
        return MarkerTracker(frames, intrinsics, layout)
    except HandplanError:
        frames.close()
        raise


def checked_layout(layout: str | Path | MarkerLayout | None = None, fingers: int = 2) -> MarkerLayout:
    """A marker layout from a file, a `MarkerLayout` or the default of a hand of `fingers` fingers, checked
    (a layout of another finger count is a one-line error)."""
    if isinstance(layout, (str, Path)):
        layout = load_marker_layout(layout, fingers)
    layout = validate_layout(layout or MarkerLayout.for_fingers(fingers))
    if layout.n_fingers != fingers:
        raise InputError("marker layout", "fingers", f"{len(layout.fingers)} finger markers, for a hand of "
                                                     f"{layout.n_fingers} fingers; this hand has {fingers} "
                                                     f"({2 * fingers} markers)")
    return layout
