"""Marker tracking: rendered images of known states -> poses, lost and jumping markers,
recorded sources standing in for the camera, and the errors before anything moves."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from handplan.errors import InputError  # noqa: E402
from handplan.hardware.camera import (ImageFolder, Intrinsics, LiveCamera, VideoFile, load_intrinsics,  # noqa: E402
                                      open_camera, save_intrinsics)
from handplan.hardware.marker_layout import (MarkerLayout, MarkerSpec, load_marker_layout,  # noqa: E402
                                            square_corners)
from handplan.hardware.markers import MarkerTracker, edge_refined_corners, open_pose_source  # noqa: E402
from handplan.hardware.pose import PoseSource  # noqa: E402
from handplan.emulator.camera import synthetic_pose_source, DEFAULT_INTRINSICS, SyntheticCamera  # noqa: E402

cv2.setNumThreads(1)

# a grasp as the simulator holds cyl35: object centre, then f1..f4 (m) around it
_GRASP = np.array([30.5, 103.8, 0.0, -0.0016, 0.0687, 0.0621, 0.0687, 0.0020, 0.0989, 0.0589, 0.0989, 85.0, -86.6])
POS_TOL_MM = 0.5
ANGLE_TOL = math.radians(0.5)
FINGER_TOL_M = 0.0003


def grasp_row(x=30.5, y=103.8, angle=0.0) -> np.ndarray:
    """A RUM row with the object at (x, y, angle) and the fingers moved along with it."""
    row = _GRASP.copy()
    dx, dy = x - row[0], y - row[1]
    row[0:3] = x, y, angle
    row[3:11] += np.tile([dx / 1000.0, dy / 1000.0], 4)
    return row


class Scene:
    """A synthetic camera showing whatever row is set, and a tracker on it."""

    def __init__(self, **camera_options):
        self.row = grasp_row()
        self.camera = SyntheticCamera(lambda: self.row, **camera_options)
        self.tracker = MarkerTracker(self.camera, self.camera.intrinsics, self.camera.layout)

    def read(self, row):
        self.row = np.asarray(row, dtype=float)
        return self.tracker.read()


def angle_error(a, b) -> float:
    return abs(math.remainder(a - b, 2 * math.pi))


def assert_matches(reading, row):
    assert reading.valid, reading.reason
    assert math.hypot(reading.values[0] - row[0], reading.values[1] - row[1]) < POS_TOL_MM
    assert angle_error(reading.values[2], row[2]) < ANGLE_TOL
    assert np.all(np.abs(reading.values[3:11] - row[3:11]) < FINGER_TOL_M)
    assert reading.fingers_seen.all()


@pytest.fixture(scope="module")
def scene():
    return Scene()


POSES = [(30.5, 103.8, 0.0), (12.0, 95.0, 0.7), (48.0, 128.0, -1.3), (25.0, 140.0, 3.1), (40.0, 85.0, -2.6)]


@pytest.mark.parametrize("pose", POSES)
def test_recovers_a_known_pose(scene, pose):
    row = grasp_row(*pose)
    scene.tracker.reset()  # independent poses, not a motion: no jump history
    assert_matches(scene.read(row), row)


def test_recovers_poses_through_a_tilted_distorting_camera():
    lens = Intrinsics(1350.0, 1352.0, 645.0, 470.0, (-0.15, 0.08, 0.001, -0.0005, 0.0), (1280, 960))
    scene = Scene(intrinsics=lens, tilt_deg=12.0, yaw_deg=8.0, noise=3.0, blur_sigma=0.7, seed=3)
    for pose in POSES[:3]:
        row = grasp_row(*pose)
        scene.tracker.reset()
        assert_matches(scene.read(row), row)


def test_edge_fit_corners_beat_the_detector_on_turned_markers():
    """cornerSubPix is biased by tenths of a pixel on turned markers; the edge fit is not."""
    scene = Scene(noise=1.5)
    detector = scene.tracker._detector
    worst_detector, worst_fit = 0.0, 0.0
    for degrees in range(0, 91, 15):
        row = grasp_row(angle=math.radians(degrees))
        image = scene.camera.render(row)
        corners, ids, _ = detector.detectMarkers(image)
        quad = corners[list(ids.ravel()).index(1)].reshape(4, 2)
        x, y, a = scene.camera.marker_poses(row)["object"]
        c, s = math.cos(a), math.sin(a)
        square = square_corners(20.0)
        truth = scene.camera.project(np.column_stack(
            [x + c * square[:, 0] - s * square[:, 1], y + s * square[:, 0] + c * square[:, 1], np.zeros(4)]))
        fitted = edge_refined_corners(image, quad, 6, DEFAULT_INTRINSICS)
        fitted_px = fitted * (DEFAULT_INTRINSICS.fx, DEFAULT_INTRINSICS.fy) + (DEFAULT_INTRINSICS.cx,
                                                                              DEFAULT_INTRINSICS.cy)
        worst_detector = max(worst_detector, np.abs(quad - truth).max())
        worst_fit = max(worst_fit, np.abs(fitted_px - truth).max())
    assert worst_fit < 0.08
    assert worst_fit < worst_detector / 2


def test_markers_above_the_base_plane_use_their_heights():
    layout = MarkerLayout(object=MarkerSpec(1, 20.0, height=25.0))
    scene = Scene(layout=layout, tilt_deg=10.0)
    row = grasp_row(45.0, 120.0, 0.4)
    assert_matches(scene.read(row), row)
    # read as if the object marker lay on the base plane, the same view is rejected or off
    flat = MarkerTracker(scene.camera, scene.camera.intrinsics, MarkerLayout())
    wrong = flat.read()
    assert not wrong.valid or math.hypot(wrong.values[0] - row[0], wrong.values[1] - row[1]) > 2.0


def test_a_pose_source():
    scene = Scene()
    assert isinstance(scene.tracker, PoseSource)
    reading = scene.read(grasp_row())
    assert reading.values.shape == (11,) and reading.stamp > 0


def test_lost_object_marker_is_nan_and_invalid():
    scene = Scene()
    row = grasp_row()
    row[0:3] = np.nan
    reading = scene.read(row)
    assert not reading.valid
    assert "object marker (id 1) lost" in reading.reason
    assert np.all(np.isnan(reading.values[0:3]))
    assert np.all(np.isfinite(reading.values[3:11]))  # the fingers are still tracked


def test_lost_finger_marker_is_nan_but_the_reading_stays_valid():
    scene = Scene(hidden=("f3",))
    row = grasp_row()
    reading = scene.read(row)
    assert reading.valid
    assert reading.fingers_seen.tolist() == [True, True, False, True]
    assert np.all(np.isnan(reading.values[7:9]))  # f3x, f3y
    assert abs(reading.values[0] - row[0]) < POS_TOL_MM


def test_an_injected_dropout_and_how_long_it_lasts():
    scene = Scene(occlusions=[(1, 2, "object")])  # frames 1 and 2 lose the object
    row = grasp_row()
    readings = [scene.read(row) for _ in range(4)]
    assert [r.valid for r in readings] == [True, False, False, True]
    assert "object marker (id 1) lost" in readings[1].reason
    assert scene.tracker.invalid_for() == 0.0
    assert scene.tracker.invalid_for(now=readings[1].stamp + 1.0) == 0.0  # valid again: no dropout
    long = Scene(occlusions=[(0, 10, ("object", "f1"))])
    start = long.read(row)
    assert not start.valid and not start.fingers_seen[0]
    long.read(row)
    assert long.tracker.invalid_for(now=start.stamp + 1.0) == pytest.approx(1.0)


def test_lost_base_marker_invalidates_everything():
    scene = Scene(hidden=("base",))
    reading = scene.read(grasp_row())
    assert not reading.valid and "base marker" in reading.reason
    assert np.all(np.isnan(reading.values))


def test_a_jump_is_flagged_once_then_trusted_again():
    scene = Scene()
    assert scene.read(grasp_row(30.5, 103.8)).valid
    jumped = scene.read(grasp_row(30.5 + 25.0, 103.8))
    assert not jumped.valid
    assert "object marker jumped" in jumped.reason
    assert np.all(np.isnan(jumped.values[0:3]))  # a suspect value is not handed on
    # the fingers moved by the same 25 mm: they are flagged too
    assert not jumped.fingers_seen.any()
    row = grasp_row(30.5 + 25.0, 103.8)
    assert_matches(scene.read(row), row)  # consistent with the previous frame: accepted


def test_a_sudden_turn_is_flagged():
    scene = Scene()
    assert scene.read(grasp_row(angle=0.0)).valid
    turned = scene.read(grasp_row(angle=1.2))
    assert not turned.valid and "turned" in turned.reason


def test_image_folder_stands_in_for_the_camera(tmp_path):
    cam = SyntheticCamera(lambda: grasp_row())
    rows = [grasp_row(30.5 + 0.8 * k, 103.8 - 0.5 * k, 0.05 * k) for k in range(3)]
    for k, row in enumerate(rows):
        assert cv2.imwrite(str(tmp_path / f"frame_{k:03d}.png"), cam.render(row))
    (tmp_path / "notes.txt").write_text("not an image")
    tracker = MarkerTracker(ImageFolder(tmp_path), DEFAULT_INTRINSICS)
    for row in rows:
        assert_matches(tracker.read(), row)
    end = tracker.read()
    assert not end.valid and tracker.exhausted and "no more frames" in end.reason


def test_video_file_stands_in_for_the_camera(tmp_path):
    cam = SyntheticCamera(lambda: grasp_row(), noise=0.0)
    path = tmp_path / "run.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (1280, 960), isColor=False)
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG video")
    rows = [grasp_row(30.5, 103.8 + k, 0.1 * k) for k in range(2)]
    for row in rows:
        writer.write(cam.render(row))
    writer.release()
    with open_pose_source(str(path), intrinsics=DEFAULT_INTRINSICS) as tracker:
        assert isinstance(tracker.frames, VideoFile)
        for row in rows:
            reading = tracker.read()
            assert reading.valid, reading.reason
            # JPEG artefacts cost some accuracy; the marker is still found where it is
            assert math.hypot(reading.values[0] - row[0], reading.values[1] - row[1]) < 1.0
        assert not tracker.read().valid and tracker.exhausted


def test_markers_never_seen_fail_before_anything_moves(tmp_path):
    cam = SyntheticCamera(lambda: grasp_row(), hidden=("object",))
    for k in range(2):
        cv2.imwrite(str(tmp_path / f"{k}.png"), cam.render(grasp_row()))
    tracker = MarkerTracker(ImageFolder(tmp_path), DEFAULT_INTRINSICS)
    with pytest.raises(InputError) as err:
        tracker.wait_for_markers(timeout=5.0)
    message = str(err.value)
    assert "object (id 1)" in message and "2 frames" in message and "\n" not in message


def test_wait_for_markers_returns_the_first_complete_reading():
    scene = Scene()
    reading = scene.tracker.wait_for_markers(timeout=1.0, require_fingers=True)
    assert reading.valid and reading.fingers_seen.all()
    hidden = Scene(hidden=("f2",))
    with pytest.raises(InputError, match=r"f2 \(id 3\)"):
        hidden.tracker.wait_for_markers(timeout=0.3, require_fingers=True)


def test_image_size_must_match_the_intrinsics(tmp_path):
    cam = SyntheticCamera(lambda: grasp_row())
    cv2.imwrite(str(tmp_path / "a.png"), cv2.resize(cam.render(grasp_row()), (640, 480)))
    tracker = MarkerTracker(ImageFolder(tmp_path), DEFAULT_INTRINSICS)
    with pytest.raises(InputError, match="640x480 but the intrinsics are for 1280x960"):
        tracker.read()


# --- intrinsics files ----------------------------------------------------------


def test_intrinsics_round_trip_in_every_shape(tmp_path):
    lens = Intrinsics(1401.5, 1399.0, 641.0, 478.5, (-0.1, 0.02, 0.0, 0.001, 0.0), (1280, 960))
    for name in ("cam.yaml", "cam.json"):
        save_intrinsics(tmp_path / name, lens)
        assert load_intrinsics(tmp_path / name) == lens
    ros = {"image_width": 1280, "image_height": 960,
           "camera_matrix": {"rows": 3, "cols": 3, "data": lens.matrix.ravel().tolist()},
           "distortion_coefficients": {"rows": 1, "cols": 5, "data": list(lens.distortion)}}
    (tmp_path / "ros.json").write_text(json.dumps(ros))
    assert load_intrinsics(tmp_path / "ros.json") == lens
    fs = cv2.FileStorage(str(tmp_path / "opencv.yml"), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 1280)
    fs.write("image_height", 960)
    fs.write("camera_matrix", lens.matrix)
    fs.write("distortion_coefficients", np.array(lens.distortion).reshape(1, 5))
    fs.release()
    assert load_intrinsics(tmp_path / "opencv.yml") == lens


@pytest.mark.parametrize("text, field", [
    ("fx: 1400\nfy: 1400\ncx: 640\n", "cy"),
    ("fx: -5\nfy: 1400\ncx: 640\ncy: 480\n", "fx"),
    ("fx: 1400\nfy: 1400\ncx: 640\ncy: 480\ndistortion: [0.1, 0.2, 0.3]\n", "distortion"),
    ("fx: 1400\nfy: 1400\ncx: 640\ncy: 480\nimage_size: [1280]\n", "image_size"),
    ("fx: one\nfy: 1400\ncx: 640\ncy: 480\n", "fx"),
    ("camera_matrix: {rows: 2, cols: 2, data: [1, 0, 0, 1]}\n", "camera_matrix"),
    ("fx: [1400\n", None),
    ("- just a list\n", None),
])
def test_bad_intrinsics_file_names_file_and_field(tmp_path, text, field):
    path = tmp_path / "cam.yaml"
    path.write_text(text)
    with pytest.raises(InputError) as err:
        load_intrinsics(path)
    assert err.value.source == str(path)
    assert err.value.field == field
    assert "\n" not in str(err.value)


def test_missing_intrinsics_file(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_intrinsics(tmp_path / "none.yaml")


# --- cameras and the factory -----------------------------------------------------


def test_camera_that_does_not_open():
    with pytest.raises(InputError, match="camera 97: does not open"):
        LiveCamera(97)
    with pytest.raises(InputError, match="camera 97"):
        open_pose_source("97", intrinsics=DEFAULT_INTRINSICS)


def test_camera_specs_that_are_not_sources(tmp_path):
    with pytest.raises(InputError, match="not a camera index"):
        open_camera(str(tmp_path / "missing.mp4"))
    bad = tmp_path / "bad.mp4"
    bad.write_text("not a video")
    with pytest.raises(InputError, match="cannot open this video"):
        open_camera(str(bad))
    with pytest.raises(InputError, match="no images"):
        open_camera(str(tmp_path / ""))  # a folder holding no images
    with pytest.raises(InputError, match="needs its intrinsics"):
        open_pose_source("0")
    with pytest.raises(InputError, match="synthetic_pose_source"):
        open_pose_source("synthetic")  # the emulator's camera is opened by the emulator package


def test_synthetic_pose_source_tracks_the_simulated_hand():
    from handplan.hardware.sim_hand import SimHand

    hand = SimHand("cyl35", seed=0)
    assert hand.grasp()
    with synthetic_pose_source(hand.observe, obj="cyl35") as tracker:
        tracker.wait_for_markers(timeout=1.0, require_fingers=True)
        for _ in range(3):
            hand.apply((-1.0, 1.0))
            assert_matches(tracker.read(), hand.observe())


# --- marker layout files -----------------------------------------------------------


def test_marker_layout_file(tmp_path):
    path = tmp_path / "markers.yaml"
    path.write_text("dictionary: DICT_5X5_100\nbase: {id: 10, size: 50}\n"
                    "fingers: {ids: [11, 12, 13, 14], size: 10}\nbase_pose: [30, -20, 0.1]\n")
    layout = load_marker_layout(path)
    assert layout.base.id == 10 and layout.base.size == 50.0
    assert [f.id for f in layout.fingers] == [11, 12, 13, 14]
    assert layout.base_pose == (30.0, -20.0, 0.1)
    # a non-default layout renders and tracks, including a turned base marker
    scene = Scene(layout=layout)
    row = grasp_row(35.0, 110.0, 0.9)
    assert_matches(scene.read(row), row)


@pytest.mark.parametrize("text, field", [
    ("colour: red\n", "colour"),
    ("dictionary: DICT_9X9_1\n", "dictionary"),
    ("object: {id: 0}\n", "object.id"),
    ("base: {id: 60}\n", "base.id"),
    ("fingers: {ids: [2, 3]}\n", "fingers.ids"),
    ("base: {size: -4}\n", "base.size"),
    ("base_pose: [1, 2]\n", "base_pose"),
])
def test_bad_marker_layout(tmp_path, text, field):
    path = tmp_path / "markers.yaml"
    path.write_text(text)
    with pytest.raises(InputError) as err:
        load_marker_layout(path)
    assert err.value.field == field
