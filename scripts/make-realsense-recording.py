#!/usr/bin/env python3
"""Makes a librealsense recording (.db3) of a software RealSense: a colour
stream (RGB8) and a depth stream (Z16, 1 mm units) of known content, which
`driver = "realsense"` plays back as the device. The tests make one; it also
shows what a recording holds.

Colour frame i: red = 8·i mod 256, green rising left to right, blue 100.
Depth frame i: 500 + 10·i mm everywhere.

    .venv/bin/python scripts/make-realsense-recording.py OUT.db3 \\
        [--width 64 --height 48 --fps 30 --frames 60 --serial 000000000042]
"""

import argparse
import time

import numpy as np
import pyrealsense2 as rs


def stream(kind, uid, fmt, bpp, w, h, fps, intrinsics):
    s = rs.video_stream()
    s.type, s.index, s.uid = kind, 0, uid
    s.width, s.height, s.fps, s.bpp, s.fmt = w, h, fps, bpp, fmt
    s.intrinsics = intrinsics
    return s


def frame(pixels, bpp, width, i, fps, profile):
    f = rs.software_video_frame()
    f.pixels, f.bpp, f.stride = pixels, bpp, width * bpp
    f.timestamp, f.domain, f.frame_number = i * 1000.0 / fps, rs.timestamp_domain.hardware_clock, i
    f.profile = profile
    return f


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out")
    p.add_argument("--width", type=int, default=64)
    p.add_argument("--height", type=int, default=48)
    p.add_argument("--fps", type=int, default=30)
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--serial", default="000000000042")
    a = p.parse_args()
    w, h = a.width, a.height

    device = rs.software_device()
    device.register_info(rs.camera_info.name, "Foresight test RealSense")
    device.register_info(rs.camera_info.serial_number, a.serial)
    intr = rs.intrinsics()
    intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = w, h, w, w, w / 2, h / 2
    intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
    colour = device.add_sensor("RGB Camera")
    colour_profile = colour.add_video_stream(stream(rs.stream.color, 0, rs.format.rgb8, 3, w, h, a.fps, intr))
    depth = device.add_sensor("Stereo Module")
    depth_profile = depth.add_video_stream(stream(rs.stream.depth, 1, rs.format.z16, 2, w, h, a.fps, intr))
    depth.add_read_only_option(rs.option.depth_units, 0.001)

    recorder = rs.recorder(a.out, device)
    sink = rs.frame_queue(2 * a.frames)
    colour.open(colour_profile)
    depth.open(depth_profile)
    colour.start(sink)
    depth.start(sink)
    green = np.linspace(0, 255, w).astype(np.uint8)
    for i in range(a.frames):
        rgb = np.empty((h, w, 3), np.uint8)
        rgb[..., 0], rgb[..., 1], rgb[..., 2] = (8 * i) % 256, green[None, :], 100
        colour.on_video_frame(frame(rgb, 3, w, i, a.fps, colour_profile.as_video_stream_profile()))
        z = np.full((h, w), 500 + 10 * i, np.uint16)
        depth.on_video_frame(frame(z, 2, w, i, a.fps, depth_profile.as_video_stream_profile()))
        # The recording keeps the times frames arrived: they play back at this rate.
        time.sleep(1.0 / a.fps)
    for s in (colour, depth):
        s.stop()
        s.close()
    del recorder
    print(f"{a.out}: {a.frames} frames of {w}×{h} at {a.fps} fps, serial {a.serial}")


if __name__ == "__main__":
    main()
