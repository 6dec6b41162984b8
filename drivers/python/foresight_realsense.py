"""Intel RealSense cameras through pyrealsense2 (loaded by
drivers/src/camera/realsense.rs): the colour stream as RGB, and optionally
depth aligned to it, from a device by serial number or from a librealsense
recording (.db3 or .bag) played back as the device."""

import time

import numpy as np
import pyrealsense2 as rs


def _modes(device):
    """The colour modes a device offers, as 'WxH@fps' sorted."""
    out = set()
    for sensor in device.query_sensors():
        for p in sensor.get_stream_profiles():
            if p.stream_type() == rs.stream.color and p.format() == rs.format.rgb8:
                v = p.as_video_stream_profile()
                out.add((v.width(), v.height(), p.fps()))
    return [f"{w}x{h}@{f}" for (w, h, f) in sorted(out)]


def list_devices():
    """[(serial, name, firmware, usb type, [colour modes])] of every connected device."""
    out = []
    for d in rs.context().query_devices():
        info = lambda k: d.get_info(k) if d.supports(k) else ""
        out.append(
            (
                info(rs.camera_info.serial_number),
                info(rs.camera_info.name),
                info(rs.camera_info.firmware_version),
                info(rs.camera_info.usb_type_descriptor),
                _modes(d),
            )
        )
    return out


class Camera:
    def __init__(self, serial, recording, width, height, fps, depth, looped):
        self.width, self.height, self.depth = width, height, depth
        cfg = rs.config()
        if recording:
            cfg.enable_device_from_file(recording, repeat_playback=looped)
        else:
            connected = {d.get_info(rs.camera_info.serial_number): d for d in rs.context().query_devices()}
            if serial not in connected:
                have = ", ".join(sorted(connected)) or "none"
                raise LookupError(f"no RealSense with serial {serial} is connected (connected: {have})")
            modes = _modes(connected[serial])
            if f"{width}x{height}@{int(fps)}" not in modes:
                raise LookupError(
                    f"RealSense {serial} has no colour mode {width}x{height}@{fps:g} (it has: {', '.join(modes)})"
                )
            cfg.enable_device(serial)
        cfg.enable_stream(rs.stream.color, width, height, rs.format.rgb8, int(fps))
        if depth:
            cfg.enable_stream(rs.stream.depth, rs.format.z16, int(fps))
        self.pipeline = rs.pipeline()
        profile = self.pipeline.start(cfg)
        device = profile.get_device()
        self.playback = None
        if recording:
            # A recording plays at the rate it was recorded, as the device would.
            self.playback = device.as_playback()
            self.playback.set_real_time(True)
        self.serial = device.get_info(rs.camera_info.serial_number)
        self.name = device.get_info(rs.camera_info.name)
        self.align = rs.align(rs.stream.color) if depth else None
        # Depth in millimetres: the sensor's unit (1 mm on D400, 0.25 mm on L515).
        self.depth_to_mm = 1.0
        if depth:
            sensor = device.first_depth_sensor()
            if sensor.supports(rs.option.depth_units):
                self.depth_to_mm = sensor.get_option(rs.option.depth_units) * 1000.0

    def describe(self):
        """(serial, name)"""
        return self.serial, self.name

    def read(self, timeout_ms):
        """(RGB bytes, depth bytes (u16 mm, little endian) or None, age of
        the frame at its host capture time in s or None, frame number);
        None when no frame came within the timeout; "end" at the end of a
        recording that does not loop."""
        ok, frames = self.pipeline.try_wait_for_frames(timeout_ms)
        if not ok:
            if self.playback is not None and self.playback.current_status() == rs.playback_status.stopped:
                return "end"
            return None
        if self.align is not None:
            frames = self.align.process(frames)
        colour = frames.get_color_frame()
        if not colour:
            return None
        rgb = np.asanyarray(colour.get_data())
        if rgb.shape != (self.height, self.width, 3):
            raise ValueError(f"a colour frame of shape {rgb.shape}, expected {(self.height, self.width, 3)}")
        depth = None
        if self.align is not None:
            d = frames.get_depth_frame()
            if d:
                z = np.asanyarray(d.get_data())
                if abs(self.depth_to_mm - 1.0) > 1e-6:
                    z = np.clip(np.rint(z * self.depth_to_mm), 0, 65535).astype(np.uint16)
                depth = z.astype("<u2").tobytes()
        age = None
        # Global and system time are the host's wall clock, in ms: the frame's
        # age now is its capture time on any clock. A hardware clock is not.
        if colour.get_frame_timestamp_domain() in (rs.timestamp_domain.global_time, rs.timestamp_domain.system_time):
            age = time.time() - colour.get_timestamp() / 1000.0
        return rgb.tobytes(), depth, age, colour.get_frame_number()

    def close(self):
        try:
            self.pipeline.stop()
        except RuntimeError:
            pass
