"""OpenCV capture of one camera, giving JPEG bytes with a capture timestamp.

On a V4L2 device the camera is asked for MJPG at the configured size and rate, and CAP_PROP_CONVERT_RGB=0
makes OpenCV hand over each buffer undecoded: the JPEG the camera compressed goes out as is (no decode, no
re-encode;
at 640x360 x 100 Hz that saves ~5 ms of CPU per frame). A video file is opened with CAP_PROP_FORMAT=-1, which
returns the raw packets (each one JPEG for an MJPG .avi), so files exercise the same pass-through path; tests
use that. A source that only yields decoded images (YUYV, a PNG sequence) is JPEG-encoded here.

The timestamp is taken on the deployment clock right after grab() returns: the moment the frame became
available to the host, which is what the policy sees. (The V4L2 buffer time would be earlier by the USB
transfer, but it is on CLOCK_MONOTONIC, not the deployment clock.)
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from common.errors import BiactError


@dataclass(slots=True)
class Captured:
    data: bytes
    width: int
    height: int
    t_ns: int
    passthrough: bool


def _is_device(source: str | int) -> bool:
    return isinstance(source, int) or str(source).startswith("/dev/video") or str(source).isdigit()


class OpenCVCapture:
    def __init__(
        self,
        source: str | int,
        *,
        width: int = 640,
        height: int = 360,
        fps: float = 30.0,
        fourcc: str = "MJPG",
        jpeg_quality: int = 90,
        clock_ns: Callable[[], int] = time.time_ns,
        pace: bool | None = None,
        loop: bool = False,
    ) -> None:
        self.source, self.fps, self.jpeg_quality = source, float(fps), int(jpeg_quality)
        self.width, self.height = int(width), int(height)
        self.clock_ns = clock_ns
        self.is_device = _is_device(source)
        self.pace = (not self.is_device) if pace is None else pace  # a file would be read as fast as possible
        self.loop = loop
        self.fourcc = fourcc
        self.cap = self._open()
        self._next = time.monotonic()
        self.eof = False

    def _open(self) -> cv2.VideoCapture:
        src = int(self.source) if self.is_device and str(self.source).isdigit() else str(self.source)
        if self.is_device:
            cap = cv2.VideoCapture(src, cv2.CAP_V4L2)
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*self.fourcc))
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
            cap.set(cv2.CAP_PROP_FPS, self.fps)
            if self.fourcc == "MJPG":
                cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)
        else:
            cap = cv2.VideoCapture(src, cv2.CAP_FFMPEG)
            if int(cap.get(cv2.CAP_PROP_FOURCC)) == cv2.VideoWriter_fourcc(*"MJPG"):
                cap.set(cv2.CAP_PROP_FORMAT, -1)  # raw packets: each one is a JPEG
        if not cap.isOpened():
            raise BiactError(f"cannot open camera source {self.source!r}")
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if w and h:
            self.width, self.height = w, h  # what the device actually agreed to
        return cap

    def read(self) -> Captured | None:
        """The next frame, or None when the source failed or ended (see .eof)."""
        if self.pace:
            self._next += 1.0 / self.fps
            delay = self._next - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                self._next = time.monotonic()  # fell behind: no burst to catch up
        if not self.cap.grab():
            if not self.is_device and self.loop:
                self.cap.release()
                self.cap = self._open()
                if self.cap.grab():
                    return self._retrieve()
            self.eof = not self.is_device
            return None
        return self._retrieve()

    def _retrieve(self) -> Captured | None:
        t_ns = self.clock_ns()
        ok, frame = self.cap.retrieve()
        if not ok or frame is None:
            return None
        if frame.ndim == 1 or (frame.ndim == 2 and frame.shape[0] == 1):
            raw = frame.tobytes()
            if raw[:2] == b"\xff\xd8":
                return Captured(raw, self.width, self.height, t_ns, True)
            img = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR)
            if img is None:
                return None
            frame = img
        if frame.ndim == 2:
            frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
        ok, enc = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            return None
        return Captured(enc.tobytes(), frame.shape[1], frame.shape[0], t_ns, False)

    def close(self) -> None:
        self.cap.release()
