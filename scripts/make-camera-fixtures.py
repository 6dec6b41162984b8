#!/usr/bin/env python3
"""Makes the camera-conversion fixtures in drivers/tests/fixtures/camera/:
what a UVC webcam hands over (a packed YUYV 4:2:2 buffer, and an MJPEG
frame with its Huffman tables, without them, and without them but marked
`AVI1` as webcams send it) and
FFmpeg's own RGB decode of each, through PyAV. The picture is the project's
sim render with colour bars over its top rows, so that both chroma and fine
detail are exercised.

    .venv/bin/python scripts/make-camera-fixtures.py SOURCE.ppm

SOURCE is any RGB picture (P6 PPM) at least 128×96; it is cut to 128×96.
"""

import fractions
import json
import pathlib
import sys

import av
import numpy as np

W, H = 128, 96
OUT = pathlib.Path(__file__).resolve().parent.parent / "drivers/tests/fixtures/camera"


def read_ppm(path):
    data = pathlib.Path(path).read_bytes()
    parts = data.split(maxsplit=4)
    assert parts[0] == b"P6", "a binary PPM (P6) is needed"
    w, h = int(parts[1]), int(parts[2])
    return np.frombuffer(parts[4][: w * h * 3], np.uint8).reshape(h, w, 3)


def picture(source):
    rgb = read_ppm(source)
    y0, x0 = (rgb.shape[0] - H) // 2, (rgb.shape[1] - W) // 2
    rgb = rgb[y0 : y0 + H, x0 : x0 + W].copy()
    bars = [(255, 255, 255), (255, 255, 0), (0, 255, 255), (0, 255, 0), (255, 0, 255), (255, 0, 0), (0, 0, 255), (0, 0, 0)]
    for i, c in enumerate(bars):
        rgb[:16, i * W // 8 : (i + 1) * W // 8] = c
    return rgb


def rgb_of(frame):
    """FFmpeg's conversion to RGB at its exact setting (swscale's default
    trades a level or two of rounding for speed)."""
    graph = av.filter.Graph()
    src = graph.add_buffer(width=frame.width, height=frame.height, format=frame.format.name, time_base=fractions.Fraction(1, 30))
    scale = graph.add("scale", "flags=accurate_rnd+full_chroma_int+bitexact")
    rgb = graph.add("format", "rgb24")
    sink = graph.add("buffersink")
    src.link_to(scale)
    scale.link_to(rgb)
    rgb.link_to(sink)
    graph.configure()
    frame.pts = 0
    graph.push(frame)
    return graph.pull().to_ndarray()


def yuyv(rgb):
    frame = av.VideoFrame.from_ndarray(rgb, format="rgb24").reformat(format="yuyv422", dst_colorspace="itu601")
    plane = frame.planes[0]
    raw = bytes(plane)
    stride = plane.line_size
    packed = b"".join(raw[y * stride : y * stride + W * 2] for y in range(H))
    return packed, rgb_of(frame)


def mjpeg(rgb):
    enc = av.CodecContext.create("mjpeg", "w")
    enc.width, enc.height, enc.pix_fmt = W, H, "yuvj422p"
    enc.time_base = fractions.Fraction(1, 30)
    # Webcams use the standard tables, which is what lets them leave them out.
    enc.options = {"huffman": "default", "qscale": "3"}
    enc.flags |= av.codec.context.Flags.qscale
    frame = av.VideoFrame.from_ndarray(rgb, format="rgb24").reformat(format="yuvj422p")
    frame.pts = 0
    data = b"".join(bytes(p) for p in enc.encode(frame)) + b"".join(bytes(p) for p in enc.encode(None))
    return data, decode_jpeg(data)


def decode_jpeg(data):
    """FFmpeg's MJPEG decoder, then its conversion to RGB."""
    dec = av.CodecContext.create("mjpeg", "r")
    frames = list(dec.decode(av.Packet(data))) + list(dec.decode(None))
    return rgb_of(frames[0])


def without_huffman_tables(jpeg, webcam_app0=False):
    """The same JPEG with every DHT segment (0xFFC4) cut out; with
    `webcam_app0`, its APP0 also says `AVI1` (Motion-JPEG), as UVC webcams'
    frames do."""
    out, i = bytearray(jpeg[:2]), 2
    if webcam_app0:
        out += b"\xff\xe0\x00\x10AVI1" + bytes(10)
    while i < len(jpeg):
        assert jpeg[i] == 0xFF, f"marker expected at {i}"
        marker = jpeg[i + 1]
        if marker == 0xDA:  # start of scan: the rest is entropy-coded data
            out += jpeg[i:]
            break
        length = int.from_bytes(jpeg[i + 2 : i + 4], "big")
        if marker != 0xC4 and not (webcam_app0 and marker == 0xE0):
            out += jpeg[i : i + 2 + length]
        i += 2 + length
    return bytes(out)


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    rgb = picture(sys.argv[1])
    packed, yuyv_ref = yuyv(rgb)
    jpeg, jpeg_ref = mjpeg(rgb)
    bare = without_huffman_tables(jpeg)
    webcam = without_huffman_tables(jpeg, webcam_app0=True)
    assert len(bare) < len(jpeg), "the encoder wrote no Huffman tables"
    for b in (bare, webcam):
        assert np.array_equal(decode_jpeg(b), jpeg_ref), "FFmpeg decodes a table-less frame differently"
    (OUT / "frame.yuyv").write_bytes(packed)
    (OUT / "frame.yuyv.ffmpeg.rgb").write_bytes(yuyv_ref.tobytes())
    (OUT / "frame.jpg").write_bytes(jpeg)
    (OUT / "frame-no-dht.jpg").write_bytes(bare)
    (OUT / "frame-webcam.jpg").write_bytes(webcam)
    (OUT / "frame.jpg.ffmpeg.rgb").write_bytes(jpeg_ref.tobytes())
    meta = {"width": W, "height": H, "pyav": av.__version__, "ffmpeg": av.ffmpeg_version_info}
    (OUT / "fixtures.json").write_text(json.dumps(meta, indent=2) + "\n")
    print(f"wrote {OUT}: YUYV {len(packed)} B, MJPEG {len(jpeg)} B ({len(bare)} B without tables)")


if __name__ == "__main__":
    main()
