"""Rollout videos: captions drawn onto frames, encoded as MP4 (PyAV) or GIF (Pillow).

A video is a sequence of segments (one per instruction of a chain): each segment's frames get
its caption at the top, and after its last frame `hold` copies of that frame say "success" or
"fail", so the outcome stays on screen long enough to read. Frames smaller than `min_size`
pixels are enlarged (nearest neighbour, an integer factor) before drawing, since text on a
32 or 96 px image is unreadable. Files are written atomically (platform/files.py).

`fmt`: "mp4" (H.264, or MPEG-4 part 2 where the build has no H.264 encoder; yuv420p, so
dimensions are padded to even), "gif", or "auto": mp4 when PyAV can encode, else gif.
"""

from __future__ import annotations

import io
import math
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from platform.files import atomic_write_bytes

VIDEO_FORMATS = ("auto", "mp4", "gif")
MP4_CODECS = ("h264", "mpeg4")  # first one PyAV can encode wins (h264 is libx264 when built in)
SUFFIX = {"mp4": ".mp4", "gif": ".gif"}


@dataclass(frozen=True)
class Segment:
    """Consecutive frames of one instruction: the caption shown on them and how it ended."""

    caption: str
    n_frames: int
    success: bool | None = None  # None: no outcome drawn (e.g. a segment still running)


def mp4_codec() -> str | None:
    """The first codec of MP4_CODECS that the installed PyAV can encode, or None."""
    try:
        import av
    except ImportError:
        return None
    for name in MP4_CODECS:
        try:
            av.codec.Codec(name, "w")
            return name
        except Exception:  # UnknownCodecError, or a build without encoders
            continue
    return None


def resolve_format(fmt: str) -> str:
    """`fmt` with "auto" resolved to what this machine can write ("mp4" or "gif")."""
    if fmt not in VIDEO_FORMATS:
        raise ValueError(f"video format must be one of {VIDEO_FORMATS}, got {fmt!r}")
    if fmt == "auto":
        return "mp4" if mp4_codec() is not None else "gif"
    if fmt == "mp4" and mp4_codec() is None:
        raise ValueError(f"video format 'mp4': PyAV cannot encode any of {MP4_CODECS}; use 'gif' or 'auto'")
    return fmt


def upscale(frame: np.ndarray, min_size: int) -> np.ndarray:
    """`frame` (H, W, 3) enlarged by the smallest integer factor making both sides >= min_size."""
    factor = max(1, math.ceil(min_size / max(1, min(frame.shape[:2]))))
    if factor == 1:
        return frame
    return np.repeat(np.repeat(frame, factor, axis=0), factor, axis=1)


def _font(height: int):
    """A scalable font about 1/12 of the frame's height (Pillow's bundled one)."""
    from PIL import ImageFont

    size = max(9, height // 12)
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: only the fixed bitmap font
        return ImageFont.load_default()


def draw_caption(frame: np.ndarray, caption: str, outcome: bool | None = None) -> np.ndarray:
    """A copy of `frame` (uint8 HWC) with `caption` on a dark band at the top and, when
    `outcome` is given, "success" (green) or "fail" (red) at the bottom."""
    from PIL import Image, ImageDraw

    img = Image.fromarray(np.ascontiguousarray(frame[..., :3], dtype=np.uint8))
    h, w = frame.shape[:2]
    font = _font(h)
    draw = ImageDraw.Draw(img)
    char_w = max(1.0, draw.textlength("n", font=font))
    lines = textwrap.wrap(caption, width=max(8, int((w - 8) / char_w))) or [""]
    line_h = font.size + 2 if hasattr(font, "size") else 12
    lines = lines[: max(1, (h // 3) // line_h)]  # at most a third of the frame
    draw.rectangle([0, 0, w, 4 + line_h * len(lines)], fill=(0, 0, 0))
    for i, line in enumerate(lines):
        draw.text((4, 2 + i * line_h), line, fill=(255, 255, 255), font=font)
    if outcome is not None:
        text, color = ("success", (40, 200, 60)) if outcome else ("fail", (220, 40, 40))
        draw.rectangle([0, h - line_h - 4, w, h], fill=(0, 0, 0))
        draw.text((4, h - line_h - 2), text, fill=color, font=font)
    return np.asarray(img)


def captioned_frames(frames: np.ndarray, segments: Sequence[Segment], hold: int = 8,
                     min_size: int = 128) -> list[np.ndarray]:
    """The frames of a video: each segment's frames with its caption, then `hold` frames of
    its outcome; the segments must cover `frames` exactly."""
    total = sum(s.n_frames for s in segments)
    if total != len(frames):
        raise ValueError(f"segments cover {total} frames, the video has {len(frames)}")
    out: list[np.ndarray] = []
    start = 0
    for seg in segments:
        for frame in frames[start : start + seg.n_frames]:
            out.append(draw_caption(upscale(frame, min_size), seg.caption))
        if seg.success is not None and seg.n_frames > 0:
            last = draw_caption(upscale(frames[start + seg.n_frames - 1], min_size), seg.caption, seg.success)
            out.extend([last] * hold)
        start += seg.n_frames
    return out


def encode_mp4(frames: Sequence[np.ndarray], fps: int = 15) -> bytes:
    """MP4 bytes of `frames` (uint8 HWC, one size): yuv420p, dimensions padded to even."""
    import av

    codec = mp4_codec()
    if codec is None:
        raise ValueError(f"PyAV cannot encode any of {MP4_CODECS}")
    h, w = frames[0].shape[:2]
    ph, pw = h + h % 2, w + w % 2  # yuv420p halves the chroma planes: odd sizes are refused
    buf = io.BytesIO()
    with av.open(buf, mode="w", format="mp4") as container:
        stream = container.add_stream(codec, rate=fps)
        stream.width, stream.height, stream.pix_fmt = pw, ph, "yuv420p"
        for frame in frames:
            if (ph, pw) != frame.shape[:2]:
                frame = np.pad(frame, ((0, ph - h), (0, pw - w), (0, 0)), mode="edge")
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():  # flush the encoder's delayed frames
            container.mux(packet)
    return buf.getvalue()


def encode_gif(frames: Sequence[np.ndarray], fps: int = 15) -> bytes:
    """Animated GIF bytes of `frames` (uint8 HWC), looping."""
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    buf = io.BytesIO()
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:],
                   duration=max(20, round(1000 / fps)), loop=0, optimize=False)
    return buf.getvalue()


def write_video(path: str | Path, frames: Sequence[np.ndarray], fmt: str = "auto", fps: int = 15) -> Path:
    """Encode `frames` in `fmt` (see the module docstring) to `path` with the format's suffix,
    atomically; returns the path written."""
    if not len(frames):
        raise ValueError(f"no frames to write to {path}")
    fmt = resolve_format(fmt)
    data = encode_mp4(frames, fps) if fmt == "mp4" else encode_gif(frames, fps)
    path = Path(path).with_suffix(SUFFIX[fmt])
    atomic_write_bytes(path, data)
    return path


__all__ = ["Segment", "VIDEO_FORMATS", "captioned_frames", "draw_caption", "encode_gif", "encode_mp4",
           "mp4_codec", "resolve_format", "upscale", "write_video"]
