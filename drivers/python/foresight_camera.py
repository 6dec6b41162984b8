"""Cameras through PyAV (loaded by drivers/src/camera/video.rs): any FFmpeg
input - a file (looped), a network stream, a capture device by FFmpeg's own
name - as RGB frames of the setup's size, scaled by FFmpeg."""

import av


class Source:
    def __init__(self, url, input_format, options, width, height, looped):
        self.url = url
        self.input_format = input_format or None
        self.options = dict(options)
        self.width = width
        self.height = height
        self.looped = looped
        self._open()

    def _open(self):
        self.container = av.open(self.url, format=self.input_format, options=self.options)
        self.stream = self.container.streams.video[0]
        self.stream.thread_type = "AUTO"
        self.frames = self.container.decode(self.stream)

    def describe(self):
        """(codec, width, height, frames per second or 0 when it does not say)"""
        s = self.stream
        rate = s.average_rate or s.guessed_rate or 0
        return (s.codec_context.name, s.codec_context.width, s.codec_context.height, float(rate))

    def read(self):
        """(RGB bytes, presentation time s or None, whether it started over), or None at the end."""
        restarted = False
        try:
            frame = next(self.frames)
        except StopIteration:
            if not self.looped:
                return None
            self.container.close()
            self._open()
            frame = next(self.frames)
            restarted = True
        rgb = frame.reformat(width=self.width, height=self.height, format="rgb24").to_ndarray()
        t = float(frame.pts * frame.time_base) if frame.pts is not None else None
        return rgb.tobytes(), t, restarted

    def close(self):
        self.container.close()
