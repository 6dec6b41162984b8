#!/usr/bin/env python3
"""Frames of a recording beside what tokenizers decode of them, one row per
frame: the picture in assets/tokenizer/sim-cube/README.md. Run with the
project's venv (PyAV, NumPy):

    .venv/bin/python scripts/tokenizer-picture.py --foresight target/debug/foresight \\
        --clip fresh/videos/observation.images.top/chunk-000/file-000.mp4 \\
        --tokenizer OLD_DIR --tokenizer assets/tokenizer/sim-cube --out reconstruction.png

Each tokenizer encodes the first 201 frames (`tokenizer encode --clip`, at
the size it was trained at) and decodes them; the recording is box-filtered
to that size.
"""
import argparse
import subprocess
import tempfile
from pathlib import Path

import av
import numpy as np


def frames(path):
    with av.open(str(path)) as c:
        return [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]


def box(frame, h, w):
    fh, fw = frame.shape[0] // h, frame.shape[1] // w
    return frame[: h * fh, : w * fw].reshape(h, fh, w, fw, 3).mean(axis=(1, 3)).astype(np.uint8)


def write_png(image, path):
    with av.open(str(path), "w") as c:
        s = c.add_stream("png")
        s.width, s.height, s.pix_fmt = image.shape[1], image.shape[0], "rgb24"
        for p in s.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
            c.mux(p)
        for p in s.encode():
            c.mux(p)


def main():
    a = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    a.add_argument("--foresight", required=True)
    a.add_argument("--clip", required=True)
    a.add_argument("--tokenizer", action="append", required=True)
    a.add_argument("--frames", default="40,120,180")
    a.add_argument("--scale", type=int, default=2)
    a.add_argument("--out", required=True)
    args = a.parse_args()
    def run(*command):
        subprocess.run([args.foresight, "tokenizer", *command], check=True)

    decoded = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, tok in enumerate(args.tokenizer):
            codes, video = Path(tmp, f"{i}.safetensors"), Path(tmp, f"{i}.mp4")
            run("encode", "--checkpoint", tok, "--clip", args.clip, "--frames", "201", "--out", str(codes))
            run("decode", "--checkpoint", tok, "--codes", str(codes), "--out", str(video))
            decoded.append(frames(video))
    original = frames(args.clip)
    h, w = decoded[0][0].shape[:2]
    rows = []
    for n in map(int, args.frames.split(",")):
        cells = [box(original[n], h, w)] + [d[n] for d in decoded]
        gap = np.full((h, 2, 3), 255, np.uint8)
        rows.append(np.hstack([x for c in cells for x in (c, gap)][:-1]))
    gap = np.full((2, rows[0].shape[1], 3), 255, np.uint8)
    picture = np.vstack([x for r in rows for x in (r, gap)][:-1])
    write_png(picture.repeat(args.scale, axis=0).repeat(args.scale, axis=1), args.out)


if __name__ == "__main__":
    main()
