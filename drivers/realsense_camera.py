"""An Intel RealSense depth camera (the D435 of the paper) through pyrealsense2.

``pyrealsense2`` is imported only when a camera is built, so the rest of the project works
without it; install it with ``pip install pyrealsense2`` (wheels for CPython on Linux x86_64,
Windows and macOS).

Time. ``DepthFrame.time_s`` is the frame's librealsense timestamp (ms, converted to s) plus
``clock_offset_s``. The timestamp is on the clock named by ``timestamp_domain``: with the
default global time it is the host's system clock (s since the epoch), with hardware_clock
the camera's own clock. Neither is the arm (box) clock: matching frames to arm states needs
``clock_offset_s`` = box time - camera time, measured once per run (e.g. from the host time
at which a box state arrived); its default 0 leaves the camera clock as it is.

Pose. The camera's pose in the lab is not measured by the device; it comes from the config
(``cameras.positions_m`` / ``look_at_m``) or a calibration passed in as ``pose``.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from drivers.config import CamerasConfig, Scenario
from drivers.depth_camera import DepthCamera, DepthFrame, Intrinsics, camera_pose_look_at
from drivers.errors import ConfigurationError

#: The command that installs the SDK's Python bindings.
PIP_COMMAND = "pip install pyrealsense2"

#: How long ``read`` waits for a frame before giving up, ms.
FRAME_TIMEOUT_MS = 2000


def _import_rs():
    try:
        import pyrealsense2 as rs  # noqa: PLC0415 - deliberately lazy
    except ImportError as exc:
        raise ConfigurationError(
            f"cameras.backend = 'realsense' needs the Intel RealSense SDK's Python package pyrealsense2, "
            f"which is not installed: {PIP_COMMAND}") from exc
    return rs


def list_serials() -> list[str]:
    """Serial numbers of the connected RealSense devices, in the SDK's order.

    Raises:
        ConfigurationError: pyrealsense2 is not installed.
    """
    rs = _import_rs()
    return [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]


class RealSenseCamera(DepthCamera):
    """A RealSense depth stream as a ``DepthCamera``.

    Args:
        name: camera name, copied into every frame.
        serial: the device's serial number; None takes the first device found.
        pose: (4, 4) lab-from-camera transform of the depth camera (OpenCV axes), m.
        cfg: the cameras section: width_px, height_px and fps of the depth stream (a mode
            the device offers, e.g. 848x480, 640x480, 424x240 at 6/15/30/60/90 fps), and
            min_range_m / max_range_m (depths outside are set to 0).
        clock_offset_s: added to every frame's timestamp (see the module docstring), s.

    Raises:
        ConfigurationError: pyrealsense2 missing (with the pip command), no device, the
            serial not found (naming the serials found), or the stream mode refused.
    """

    def __init__(self, name: str, serial: Optional[str], pose: np.ndarray, cfg: CamerasConfig,
                 clock_offset_s: float = 0.0):
        rs = _import_rs()
        self.name = str(name)
        self.cfg = cfg
        self.clock_offset_s = float(clock_offset_s)
        pose = np.array(pose, dtype=float)
        if pose.shape != (4, 4):
            raise ValueError(f"camera {name}: pose must be 4x4, got shape {pose.shape}")
        pose.setflags(write=False)
        self._pose = pose

        ctx = rs.context()
        found = [d.get_info(rs.camera_info.serial_number) for d in ctx.query_devices()]
        if not found:
            want = f"serial {serial!r}" if serial else "any serial"
            raise ConfigurationError(
                f"camera {name}: no RealSense device found (wanted {want}; serials found: none); "
                f"check the USB 3 connection, or set cameras.backend = 'sim' or 'none'")
        if serial is None:
            serial = found[0]
        elif serial not in found:
            raise ConfigurationError(
                f"camera {name}: RealSense serial {serial!r} not found; serials found: {', '.join(found)} "
                f"(set cameras.serials)")
        self.serial = str(serial)

        dec = int(getattr(cfg, "decimation", 1))
        w, h, fps = int(cfg.width_px) * dec, int(cfg.height_px) * dec, int(round(cfg.fps))
        self._decimate = None
        if dec > 1:  # stream the native mode, hand the monitor the decimated image
            self._decimate = rs.decimation_filter()
            self._decimate.set_option(rs.option.filter_magnitude, dec)
        self._pipeline = rs.pipeline(ctx)
        config = rs.config()
        config.enable_device(self.serial)
        config.enable_stream(rs.stream.depth, w, h, rs.format.z16, fps)
        try:
            profile = self._pipeline.start(config)
        except RuntimeError as exc:
            raise ConfigurationError(
                f"camera {name} (serial {self.serial}): cannot start a {w}x{h} depth stream at {fps} fps "
                f"(cameras.width_px, height_px, fps): {exc}") from exc
        self.depth_scale_m = float(profile.get_device().first_depth_sensor().get_depth_scale())
        intr = profile.get_stream(rs.stream.depth).as_video_stream_profile().get_intrinsics()
        # decimation by d scales the pinhole model by 1/d (the filter's own output profile
        # carries the same numbers once the first frame is through)
        self._intrinsics = Intrinsics(int(intr.width) // dec, int(intr.height) // dec, float(intr.fx) / dec,
                                      float(intr.fy) / dec, float(intr.ppx) / dec, float(intr.ppy) / dec)
        #: The librealsense timestamp domain of the frames ("global_time", "hardware_clock",
        #: "system_time"); known after the first frame.
        self.timestamp_domain: Optional[str] = None
        self._last: Optional[DepthFrame] = None
        self._closed = False

    def read(self) -> DepthFrame:
        """The newest depth frame: the latest one the device delivered since the last call,
        or, if there is none yet, the next one (waiting at most ``FRAME_TIMEOUT_MS``).

        Raises:
            RuntimeError: the camera is closed, or no frame arrived in time.
        """
        if self._closed:
            raise RuntimeError(f"camera {self.name} is closed")
        frames = self._pipeline.poll_for_frames()
        if not frames:
            frames = self._pipeline.wait_for_frames(FRAME_TIMEOUT_MS)
        f = frames.get_depth_frame()
        if self._decimate is not None:
            f = self._decimate.process(f).as_depth_frame()
        raw = np.asanyarray(f.get_data())
        z = raw.astype(np.float32) * np.float32(self.depth_scale_m)
        z[(z < self.cfg.min_range_m) | (z > self.cfg.max_range_m)] = 0.0
        z.setflags(write=False)
        if self.timestamp_domain is None:
            self.timestamp_domain = str(f.get_frame_timestamp_domain()).split(".")[-1]
        self._last = DepthFrame(self.name, z, self._intrinsics, self._pose,
                                float(f.get_timestamp()) / 1000.0 + self.clock_offset_s, int(f.get_frame_number()))
        return self._last

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                self._pipeline.stop()
            except RuntimeError:  # pragma: no cover - already stopped / device gone
                pass


def pick_serials(wanted: Sequence[str], count: int) -> list[str]:
    """The serials for ``count`` cameras: ``wanted`` (cameras.serials) if given, else the
    first ``count`` devices found.

    Raises:
        ConfigurationError: pyrealsense2 missing, or fewer devices than cameras.
    """
    if wanted:
        return list(wanted)
    found = list_serials()
    if len(found) < count:
        raise ConfigurationError(
            f"cameras.positions_m has {count} camera(s) but {len(found)} RealSense device(s) are connected "
            f"(serials found: {', '.join(found) if found else 'none'})")
    return found[:count]


def realsense_cameras(scenario: Scenario, arm: object = None) -> list[RealSenseCamera]:
    """Backend ``cameras.backend = "realsense"``: one ``RealSenseCamera`` per row of
    ``cameras.positions_m`` / ``look_at_m`` (named camera0, camera1, ...), on
    ``cameras.serials`` or the first devices found; ``arm`` is not needed.

    Raises:
        ConfigurationError: pyrealsense2 missing, too few devices, or a stream refused.
    """
    cfg = scenario.cameras
    poses = [camera_pose_look_at(p, t) for p, t in zip(cfg.positions_m, cfg.look_at_m, strict=True)]
    serials = pick_serials(cfg.serials, len(poses))
    cams: list[RealSenseCamera] = []
    try:
        for k, (pose, serial) in enumerate(zip(poses, serials, strict=True)):
            cams.append(RealSenseCamera(f"camera{k}", serial, pose, cfg))
    except BaseException:
        for c in cams:
            c.close()
        raise
    return cams
