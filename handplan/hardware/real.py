"""The real hand as `handplan track --real` opens it: servos, camera and markers together.

`open_for_tracking` checks everything before anything moves: the camera (a
device index, a video, an image folder, or a pose source already open: the
emulator's synthetic camera, `handplan.emulator.camera`), the markers
seen at least once, then the port and every servo of the calibration (a
hand of d fingers: d servos, and a camera tracking its 2d finger markers;
`hand` picks the packaged calibration of its finger count when none is
given, and a calibration of another count is refused). The result is a
`RealHand`; leaving its `with` block (or any exit of the process) releases
the torque. `background_camera=True` reads the camera in its own thread
(`BackgroundPoseSource`), so the control tick never waits for an image;
`require_object=False` opens without the object in view (a collector puts
it back first), the camera still has to deliver frames.
"""

from __future__ import annotations

from handplan.errors import InputError
from handplan.hardware.servos.ticks import calibration_for
from handplan.hardware.vision.markers import MarkerTracker, open_pose_source
from handplan.hardware.vision.pose_reader import BackgroundPoseSource
from handplan.hardware.real_hand import open_real_hand

MARKER_TIMEOUT_S = 5.0


def open_for_tracking(port: str, baud: int = 57600, camera=None, intrinsics=None, calibration=None,
                      object_name: str = "cyl35", background_camera: bool = False, require_object: bool = True,
                      latency_ms: float = 16.0, hand=None):
    cal = calibration_for(calibration, hand)
    if camera is None:
        raise InputError("camera", None, "tracking needs a camera: a device index, a video file, an image "
                                           "folder, or synthetic (with `handplan hand emulate`)")
    source = camera if isinstance(camera, MarkerTracker) else open_pose_source(camera, intrinsics,
                                                                                fingers=cal.fingers)
    try:
        if source.layout.n_fingers != cal.fingers:
            raise InputError("camera", "markers", f"the camera tracks the markers of a hand of {source.layout.n_fingers} "
                                                  f"fingers; the calibration {cal.source} has {cal.fingers} actuators")
        if require_object:
            source.wait_for_markers(MARKER_TIMEOUT_S)
        if background_camera:
            source = BackgroundPoseSource(source)
        return open_real_hand(port, baud, cal, camera=source, object_name=object_name, latency_ms=latency_ms)
    except BaseException:
        source.close()
        raise
