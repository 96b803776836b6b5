"""Decoding LeRobot camera frames (MP4 videos with PyAV, PNG images with Pillow) into arrays.

A frame of (episode, timestamp) is the decoded frame nearest to the episode's start in the file
plus the timestamp, within a tolerance (docs/lerobot.md, "Videos and timestamps"). Each file is
decoded once, front to back, writing frames straight into their rows of the output (a memory
map while the cache is built), so no file is ever held in memory whole.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from .lerobot_format import LeRobotFormatError


def _to_array(frame, size: int) -> np.ndarray:
    """One decoded frame as uint8 (H, W, 3); resized by swscale to (size, size) when size > 0."""
    if size:
        return frame.to_ndarray(format="rgb24", width=size, height=size, interpolation="AREA")
    return frame.to_ndarray(format="rgb24")


def decode_video_rows(path: Path, times: np.ndarray, rows: np.ndarray, out: np.ndarray,
                      size: int, tolerance_s: float, key: str) -> None:
    """out[rows[i]] = the frame of `path` nearest to times[i] seconds (any order), resized to
    `size` (0: as stored); LeRobotFormatError naming file, key and time when none is within
    `tolerance_s`."""
    import av

    if not path.is_file():
        raise LeRobotFormatError(f"{path}: video of {key!r} not found")
    times = np.asarray(times, dtype=np.float64)
    order = np.argsort(times, kind="stable")
    j, n = 0, len(order)
    prev = None  # (time, frame) of the frame decoded before the current one

    def put(i: int, t: float, frame) -> None:
        if abs(t - times[i]) > tolerance_s:
            raise LeRobotFormatError(f"{path}: {key!r} has no frame within {tolerance_s}s of "
                                     f"t={times[i]:.6f}s (nearest {t:.6f}s)")
        arr = _to_array(frame, size)
        if arr.shape != out.shape[1:]:
            raise LeRobotFormatError(f"{path}: {key!r} frames are {arr.shape}, expected {out.shape[1:]} "
                                     "(info.json's shape, or the resize target)")
        out[rows[i]] = arr

    try:
        container = av.open(str(path))
    except av.error.FFmpegError as err:
        raise LeRobotFormatError(f"{path}: not a readable video ({err})") from err
    with container:
        if not container.streams.video:
            raise LeRobotFormatError(f"{path}: has no video stream ({key!r})")
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        rate = float(stream.average_rate or 1)
        for count, frame in enumerate(container.decode(stream)):
            t = frame.time if frame.time is not None else count / rate
            while j < n and times[order[j]] <= t:
                i = order[j]
                near_prev = prev is not None and times[i] - prev[0] < t - times[i]
                put(i, *(prev if near_prev else (t, frame)))
                j += 1
            prev = (t, frame)
            if j >= n:  # frames come in presentation order: no later one is nearer
                break
        while j < n:  # after the last frame
            if prev is None:
                raise LeRobotFormatError(f"{path}: {key!r} decodes to no frame")
            put(order[j], *prev)
            j += 1


def decode_image_rows(images: list, rows: np.ndarray, out: np.ndarray, size: int, key: str,
                      where: Path) -> None:
    """out[rows[i]] = encoded image i (PNG/JPEG bytes of an `image` feature), resized to `size`."""
    from PIL import Image

    for i, data in enumerate(images):
        if not data:
            raise LeRobotFormatError(f"{where}: {key!r} row {i} holds no image bytes")
        with Image.open(io.BytesIO(data)) as img:
            img = img.convert("RGB")
            if size:
                img = img.resize((size, size), Image.Resampling.BOX)
            arr = np.asarray(img)
        if arr.shape != out.shape[1:]:
            raise LeRobotFormatError(f"{where}: {key!r} images are {arr.shape}, expected {out.shape[1:]}")
        out[rows[i]] = arr
