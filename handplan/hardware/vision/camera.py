"""Camera frames and camera intrinsics for the marker tracker.

A `FrameSource` hands out grayscale frames, one per `read()`: a live camera
(`LiveCamera`, by device index), a recorded video (`VideoFile`) or a folder of
images (`ImageFolder`, frames in sorted file-name order) standing in for it.
`read()` returns None once a recording is exhausted or a live camera stalls.

Intrinsics come from a YAML or JSON file in one of three shapes::

    # 1. plain
    fx: 1480.0
    fy: 1480.0
    cx: 640.0
    cy: 480.0
    distortion: [-0.12, 0.08, 0.0, 0.0, 0.0]   # OpenCV order k1 k2 p1 p2 [k3 ...]; optional
    image_size: [1280, 960]                     # width, height; optional

    # 2. ROS camera_calibration output
    image_width: 1280
    image_height: 960
    camera_matrix: {rows: 3, cols: 3, data: [fx, 0, cx, 0, fy, cy, 0, 0, 1]}
    distortion_coefficients: {rows: 1, cols: 5, data: [k1, k2, p1, p2, k3]}

    # 3. OpenCV FileStorage YAML ("%YAML:1.0" header, !!opencv-matrix nodes), as
    #    written by OpenCV's calibration sample: camera_matrix, distortion_coefficients,
    #    image_width, image_height

OpenCV is imported lazily, so the rest of the package works without it.
"""

from __future__ import annotations

import json
import math
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import yaml

from handplan.errors import DependencyNotInstalled, InputError
from handplan.files import read_text
from handplan.hardware.safety import uninterrupted
from handplan.yamlfile import load_yaml

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
_DISTORTION_LENGTHS = (0, 4, 5, 8, 12, 14)  # the lengths OpenCV accepts


def import_cv2():
    """OpenCV, or an error naming what to install."""
    try:
        import cv2
    except ImportError:
        raise DependencyNotInstalled(
            "marker tracking needs OpenCV: pip install opencv-python-headless") from None
    return cv2


# --- intrinsics ---------------------------------------------------------------


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera with OpenCV lens distortion; pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    #: OpenCV distortion coefficients k1 k2 p1 p2 [k3 [k4 k5 k6 [s1..s4 [tx ty]]]]
    distortion: tuple[float, ...] = ()
    #: (width, height) of the images these intrinsics were calibrated for; None: any
    image_size: tuple[int, int] | None = None

    @property
    def matrix(self) -> np.ndarray:
        """(3, 3) camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> np.ndarray:
        """(n,) distortion coefficients as OpenCV takes them (zeros(5) when none)."""
        return np.array(self.distortion, dtype=float) if self.distortion else np.zeros(5)

    def to_dict(self) -> dict:
        out = {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
               "distortion": list(self.distortion)}
        if self.image_size is not None:
            out["image_size"] = list(self.image_size)
        return out


#: iterations and tolerance for inverting the lens model (OpenCV's default 5 iterations fall
#: short of 0.01 px on a strongly distorting lens)
_UNDISTORT_CRITERIA = (3, 30, 1e-10)  # cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS


def undistort_points(points: np.ndarray, intrinsics: Intrinsics, to_pixels: bool = False) -> np.ndarray:
    """(N, 2) ideal (undistorted) coordinates of (N, 2) image points: normalized
    (rays at z = 1), or pixels of the same camera without distortion when `to_pixels`."""
    cv2 = import_cv2()
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 1, 2)
    K = intrinsics.matrix
    if not any(intrinsics.distortion):
        out = (pts.reshape(-1, 2) - (intrinsics.cx, intrinsics.cy)) / (intrinsics.fx, intrinsics.fy)
    elif hasattr(cv2, "undistortPointsIter"):  # OpenCV 4
        out = cv2.undistortPointsIter(pts, K, intrinsics.dist_coeffs, None, None, _UNDISTORT_CRITERIA).reshape(-1, 2)
    else:  # OpenCV 5 folded the criteria into undistortPoints
        out = cv2.undistortPoints(pts, K, intrinsics.dist_coeffs, criteria=_UNDISTORT_CRITERIA).reshape(-1, 2)
    if to_pixels:
        out = out * (intrinsics.fx, intrinsics.fy) + (intrinsics.cx, intrinsics.cy)
    return out


def save_intrinsics(path: str | Path, intrinsics: Intrinsics) -> None:
    """Write intrinsics in the plain shape (YAML, or JSON for a .json path)."""
    path = Path(path)
    data = intrinsics.to_dict()
    if path.suffix.lower() == ".json":
        path.write_text(json.dumps(data, indent=2) + "\n")
    else:
        path.write_text(yaml.safe_dump(data, sort_keys=False))


def load_intrinsics(path: str | Path) -> Intrinsics:
    """Read intrinsics from a YAML/JSON file (any of the three shapes above)."""
    path = Path(path)
    src = str(path)
    if not path.is_file():
        raise InputError(src, None, "intrinsics file not found")
    try:
        text = read_text(path, what="intrinsics file")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(src, None, f"cannot read the intrinsics file ({exc})") from None
    if text.lstrip().startswith("%YAML"):
        return _load_opencv_storage(path)
    is_json = path.suffix.lower() == ".json"
    try:
        data = json.loads(text) if is_json else load_yaml(text)
    except (ValueError, yaml.YAMLError) as exc:  # ValueError: bad JSON, or an integer of too many digits
        reason = str(exc).splitlines()[0]
        raise InputError(src, None, f"not valid {'JSON' if is_json else 'YAML'}: {reason}") from None
    if not isinstance(data, dict):
        raise InputError(src, None, "expected a mapping with fx, fy, cx, cy (or camera_matrix)")
    return _intrinsics_from_mapping(data, src)


def _intrinsics_from_mapping(data: dict, src: str) -> Intrinsics:
    if "camera_matrix" in data or "K" in data:
        key = "camera_matrix" if "camera_matrix" in data else "K"
        k = _matrix_field(data[key], src, key)
        if k.size != 9:
            raise InputError(src, key, f"expected 9 numbers (a 3x3 matrix), got {k.size}")
        k = k.reshape(3, 3)
        fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
        dkey = next((n for n in ("distortion_coefficients", "D", "distortion") if n in data), None)
        dist = _matrix_field(data[dkey], src, dkey) if dkey else np.zeros(0)
    else:
        missing = [n for n in ("fx", "fy", "cx", "cy") if n not in data]
        if missing:
            raise InputError(src, missing[0], "missing; expected fx, fy, cx, cy (pixels) or a camera_matrix")
        fx, fy, cx, cy = (_number(data[n], src, n) for n in ("fx", "fy", "cx", "cy"))
        dkey = "distortion"
        dist = _matrix_field(data.get("distortion", []), src, dkey)
    for name, value in (("fx", fx), ("fy", fy)):
        if not value > 0:
            raise InputError(src, name, f"focal length must be positive (pixels), got {value}")
    for name, value in (("cx", cx), ("cy", cy)):
        if not math.isfinite(value):
            raise InputError(src, name, f"must be a finite number of pixels, got {value}")
    dist = dist.ravel()
    if dist.size not in _DISTORTION_LENGTHS:
        raise InputError(src, dkey, f"expected 4, 5, 8, 12 or 14 coefficients, got {dist.size}")
    if not np.all(np.isfinite(dist)):
        raise InputError(src, dkey, "coefficients must be finite numbers")
    return Intrinsics(float(fx), float(fy), float(cx), float(cy),
                      tuple(float(v) for v in dist), _image_size(data, src))


def _image_size(data: dict, src: str) -> tuple[int, int] | None:
    if "image_size" in data:
        value = data["image_size"]
        if not (isinstance(value, (list, tuple)) and len(value) == 2):
            raise InputError(src, "image_size", f"expected [width, height] in pixels, got {value!r}")
        w, h = value
        field_name = "image_size"
    elif "image_width" in data or "image_height" in data:
        w, h = data.get("image_width"), data.get("image_height")
        field_name = "image_width" if not _is_positive_int(w) else "image_height"
    else:
        return None
    if not (_is_positive_int(w) and _is_positive_int(h)):
        raise InputError(src, field_name, f"image width and height must be positive integers, got {w!r}, {h!r}")
    return int(w), int(h)


def _is_positive_int(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0 and float(value).is_integer()


def _number(value, src: str, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(src, name, f"expected a number, got {value!r}")
    return float(value)


def _matrix_field(value, src: str, name: str) -> np.ndarray:
    """A list of numbers, or a {rows, cols, data} mapping (ROS / OpenCV shape)."""
    if isinstance(value, dict):
        if "data" not in value:
            raise InputError(src, name, "expected a list of numbers or a mapping with 'data'")
        value = value["data"]
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(src, name, f"expected numbers, got {value!r}") from None
    return arr.ravel()


def _load_opencv_storage(path: Path) -> Intrinsics:
    cv2 = import_cv2()
    src = str(path)
    fs = cv2.FileStorage(src, cv2.FILE_STORAGE_READ)
    try:
        if not fs.isOpened():
            raise InputError(src, None, "OpenCV cannot parse this FileStorage YAML")
        data: dict = {}
        for key in ("camera_matrix", "K", "cameraMatrix"):
            node = fs.getNode(key)
            if not node.empty():
                data["camera_matrix"] = node.mat()
                break
        for key in ("distortion_coefficients", "D", "dist_coeffs", "distCoeffs"):
            node = fs.getNode(key)
            if not node.empty():
                data["distortion_coefficients"] = node.mat()
                break
        for key in ("image_width", "image_height"):
            node = fs.getNode(key)
            if not node.empty():
                data[key] = int(node.real())
    finally:
        fs.release()
    if data.get("camera_matrix") is None:
        raise InputError(src, "camera_matrix", "missing (looked for camera_matrix, K, cameraMatrix)")
    if "distortion_coefficients" in data and data["distortion_coefficients"] is None:
        data.pop("distortion_coefficients")
    return _intrinsics_from_mapping(data, src)


# --- frame sources ------------------------------------------------------------


@dataclass
class Frame:
    #: (H, W) uint8 grayscale image
    image: np.ndarray
    #: capture time, time.monotonic() seconds
    stamp: float
    #: frame number from this source, from 0
    index: int = 0
    #: where the frame came from (a file name for recordings)
    origin: str = field(default="")


@runtime_checkable
class FrameSource(Protocol):
    #: how errors and reports name this source ("camera 0", "video run.mp4", ...)
    name: str

    #: True once no frame will ever come again (a recording's end, an unplugged camera)
    ended: bool

    def read(self) -> Frame | None:
        """The next (live: newest) frame, or None when the source is exhausted or stalled."""

    def close(self) -> None:
        """Release the device or file."""


def to_gray(image: np.ndarray) -> np.ndarray:
    """An 8-bit grayscale copy of a camera image (BGR, BGRA or already gray)."""
    cv2 = import_cv2()
    if image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    elif image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.dtype != np.uint8:
        image = cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return image


class _QuietOpenCV:
    """Silence OpenCV's and its video backends' own messages while a device or file is
    probed: we raise our own one-line error. The backends (FFmpeg, V4L) write to the
    process's stderr directly, so file descriptor 2 is pointed at /dev/null meanwhile."""

    def __enter__(self):
        cv2 = import_cv2()
        self._log = cv2.utils.logging
        self._level = self._log.getLogLevel()
        self._log.setLogLevel(self._log.LOG_LEVEL_SILENT)
        sys.stderr.flush()
        self._saved = os.dup(2)
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 2)
        os.close(devnull)

    def __exit__(self, *exc):
        os.dup2(self._saved, 2)
        os.close(self._saved)
        self._log.setLogLevel(self._level)


class LiveCamera:
    """A camera by device index. A reader thread keeps only the newest frame, so a
    10 Hz control loop never sees frames queued up in the driver's buffer."""

    def __init__(self, index: int, width: int | None = None, height: int | None = None,
                 open_timeout: float = 3.0, frame_timeout: float = 0.5):
        cv2 = import_cv2()
        self.name = f"camera {index}"
        self.frame_timeout = frame_timeout
        with _QuietOpenCV():
            cap = cv2.VideoCapture(int(index))
            opened = cap.isOpened()
        if not opened:
            cap.release()
            raise InputError(self.name, None, "does not open (no such device, or it is in use)")
        if width:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, int(width))
        if height:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, int(height))
        self._cap = cap
        self._cond = threading.Condition()
        self._latest: Frame | None = None
        self._count = 0
        self._returned = -1
        self._running = True
        self._thread = threading.Thread(target=self._grab_loop, name=f"{self.name} reader", daemon=True)
        self._thread.start()
        with self._cond:
            if not self._cond.wait_for(lambda: self._latest is not None or not self._running, open_timeout):
                self.close()
                raise InputError(self.name, None, f"opened but gave no frame within {open_timeout:g} s")
        if self._latest is None:
            self.close()
            raise InputError(self.name, None, "opened but gave no frame")

    def _grab_loop(self) -> None:
        while self._running:
            ok, image = self._cap.read()
            stamp = time.monotonic()
            with self._cond:
                if not ok:
                    self._running = False
                else:
                    self._latest = Frame(to_gray(image), stamp, self._count, self.name)
                    self._count += 1
                self._cond.notify_all()

    @property
    def ended(self) -> bool:
        return not self._running

    def read(self) -> Frame | None:
        with self._cond:
            self._cond.wait_for(lambda: self._count - 1 > self._returned or not self._running,
                                self.frame_timeout)
            if self._latest is None or self._latest.index <= self._returned:
                return None  # stalled or unplugged: no new frame
            self._returned = self._latest.index
            return self._latest

    def close(self) -> None:
        # whatever signals arrive meanwhile: a grab thread left inside OpenCV at interpreter exit aborts it
        uninterrupted(self._close)

    def _close(self) -> None:
        self._running = False
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=2.0)
        self._cap.release()


class VideoFile:
    """A recorded video standing in for the camera: one frame per `read()`."""

    def __init__(self, path: str | Path):
        cv2 = import_cv2()
        self.path = Path(path)
        self.name = f"video {self.path}"
        if not self.path.is_file():
            raise InputError(str(self.path), None, "video file not found")
        with _QuietOpenCV():
            cap = cv2.VideoCapture(str(self.path))
            opened = cap.isOpened()
        if not opened:
            cap.release()
            raise InputError(str(self.path), None, "OpenCV cannot open this video (unknown format or codec)")
        self._cap = cap
        self._count = 0
        self.ended = False

    def read(self) -> Frame | None:
        if self.ended:
            return None
        ok, image = self._cap.read()
        if not ok:
            self.ended = True
            return None
        frame = Frame(to_gray(image), time.monotonic(), self._count, f"{self.path}#{self._count}")
        self._count += 1
        return frame

    def close(self) -> None:
        self._cap.release()


class ImageFolder:
    """A folder of images standing in for the camera, read in sorted file-name order."""

    def __init__(self, path: str | Path):
        import_cv2()
        self.path = Path(path)
        self.name = f"image folder {self.path}"
        if not self.path.is_dir():
            raise InputError(str(self.path), None, "image folder not found")
        self.files = sorted(p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.files:
            raise InputError(str(self.path), None,
                             f"no images in the folder (looked for {', '.join(IMAGE_SUFFIXES)})")
        self._next = 0

    @property
    def ended(self) -> bool:
        return self._next >= len(self.files)

    def read(self) -> Frame | None:
        cv2 = import_cv2()
        if self.ended:
            return None
        file = self.files[self._next]
        image = cv2.imread(str(file), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise InputError(str(file), None, "not a readable image")
        frame = Frame(to_gray(image), time.monotonic(), self._next, str(file))
        self._next += 1
        return frame

    def close(self) -> None:
        self._next = len(self.files)


def open_camera(spec: str | int, **live_options) -> FrameSource:
    """A frame source from a `--camera` value: a device index, a video file or an image folder."""
    if isinstance(spec, int) or (isinstance(spec, str) and spec.strip().isdigit()):
        return LiveCamera(int(spec), **live_options)
    path = Path(str(spec)).expanduser()
    if path.is_dir():
        return ImageFolder(path)
    if path.is_file():
        return VideoFile(path)
    raise InputError("camera", None,
                     f"{spec!r} is not a camera index, a video file, an image folder or 'synthetic'")
