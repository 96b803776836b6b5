"""Write episodes as a LeRobot dataset (v3.0, or the older v2.1), following docs/lerobot.md,
"Dataset layout (v3.0)" and "Version 2.1 differences": info.json, tasks, episodes metadata,
parquet frame tables and one MP4 per camera and file (PyAV).

The tests build their datasets with it, and it converts any recorded episodes into the format.
The default codec, libx264rgb at crf 0 with rgb24 frames, is lossless, so decoded frames equal
the written ones; lerobot's own default is `codec="libsvtav1", pix_fmt="yuv420p", crf=30`.
Statistics (`meta/stats.json`, `stats/...` columns) are not written: the reader does not use them.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

CHUNKS_SIZE = 1000


@dataclass
class Episode:
    """One recorded episode: camera frames, vector features and the task of every frame."""

    frames: dict[str, np.ndarray]  # camera key -> (n, H, W, 3) uint8
    vectors: dict[str, np.ndarray]  # feature key -> (n, d)
    tasks: list[str] | str  # one task string per frame, or one for the whole episode

    def __len__(self) -> int:
        return len(next(iter(self.vectors.values())))

    def task_list(self) -> list[str]:
        """The task string of each frame."""
        return [self.tasks] * len(self) if isinstance(self.tasks, str) else list(self.tasks)


def encode_video(path: Path, frames: np.ndarray, fps: int, codec: str, pix_fmt: str, crf: int) -> None:
    """Frames (n, H, W, 3) uint8 as one video stream at `fps`, frame i at i / fps seconds."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as out:
        stream = out.add_stream(codec, rate=fps, options={"crf": str(crf), "g": "2"})
        stream.width, stream.height = frames.shape[2], frames.shape[1]
        stream.pix_fmt = pix_fmt
        for f in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)


def _png(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def _frame_table(eps: list[tuple[int, Episode]], first_index: int, fps: int, task_index: dict[str, int],
                 image_keys: tuple[str, ...]):
    """The frame rows of consecutive episodes (docs/lerobot.md, "Frame table columns")."""
    import pyarrow as pa

    cols: dict[str, list] = {}
    for ep, e in eps:
        n = len(e)
        for key, vec in e.vectors.items():
            cols.setdefault(key, []).extend(np.asarray(vec, np.float32).reshape(n, -1).tolist())
        for key in image_keys:
            cols.setdefault(key, []).extend({"bytes": _png(f), "path": None} for f in e.frames[key])
        cols.setdefault("timestamp", []).extend((np.arange(n) / fps).astype(np.float32).tolist())
        cols.setdefault("frame_index", []).extend(range(n))
        cols.setdefault("episode_index", []).extend([ep] * n)
        cols.setdefault("task_index", []).extend(task_index[t] for t in e.task_list())
    cols["index"] = list(range(first_index, first_index + len(cols["frame_index"])))
    types = {"timestamp": pa.float32(), "frame_index": pa.int64(), "episode_index": pa.int64(),
             "task_index": pa.int64(), "index": pa.int64()}
    arrays = {}
    for key, values in cols.items():
        if key in types:
            arrays[key] = pa.array(values, type=types[key])
        elif key in image_keys:
            arrays[key] = pa.array(values, type=pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
        else:
            arrays[key] = pa.array(values, type=pa.list_(pa.float32(), len(values[0])))
    return pa.table(arrays)


def write_lerobot_dataset(root: str | Path, episodes: list[Episode], fps: int = 10, version: str = "v3.0",
                          codec: str = "libx264rgb", pix_fmt: str = "rgb24", crf: int = 0,
                          episodes_per_file: int = 1000, image_keys: tuple[str, ...] = ()) -> Path:
    """Write `episodes` (indices 0, 1, ...) under `root`; cameras in `image_keys` are stored as
    PNG images in the frame tables, the others as videos. v3.0 puts `episodes_per_file`
    episodes in each data and video file. Returns `root`."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if version not in ("v3.0", "v2.1"):
        raise ValueError(f"version must be 'v3.0' or 'v2.1', got {version!r}")
    root = Path(root)
    (root / "meta").mkdir(parents=True, exist_ok=True)
    first = episodes[0]
    tasks: dict[str, int] = {}
    for e in episodes:
        for t in e.task_list():
            tasks.setdefault(t, len(tasks))
    video_keys = [k for k in first.frames if k not in image_keys]
    features: dict[str, dict] = {}
    for key, frames in first.frames.items():
        h, w = frames.shape[1:3]
        features[key] = {"dtype": "image" if key in image_keys else "video", "shape": [h, w, 3],
                         "names": ["height", "width", "channels"]}
        if key not in image_keys:
            features[key]["info"] = {"video.height": h, "video.width": w, "video.codec": codec,
                                     "video.pix_fmt": pix_fmt, "video.is_depth_map": False,
                                     "video.fps": fps, "video.channels": 3, "has_audio": False}
    for key, vec in first.vectors.items():
        d = int(np.asarray(vec).reshape(len(first), -1).shape[1])
        features[key] = {"dtype": "float32", "shape": [d], "names": [f"{key}_{i}" for i in range(d)]}
    for key, dtype in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                       ("index", "int64"), ("task_index", "int64")):
        features[key] = {"dtype": dtype, "shape": [1], "names": None}
    v3 = version == "v3.0"
    per_file = episodes_per_file if v3 else 1
    info = {"codebase_version": version, "robot_type": "mdt_platform", "total_episodes": len(episodes),
            "total_frames": sum(len(e) for e in episodes), "total_tasks": len(tasks),
            "chunks_size": CHUNKS_SIZE, "fps": fps, "splits": {"train": f"0:{len(episodes)}"},
            "features": features}
    if v3:
        info.update(data_files_size_in_mb=100, video_files_size_in_mb=200,
                    data_path="data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                    video_path="videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
                    if video_keys else None)
    else:
        info.update(total_chunks=(len(episodes) - 1) // CHUNKS_SIZE + 1, total_videos=len(episodes) * len(video_keys),
                    data_path="data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
                    video_path="videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
                    if video_keys else None)
    rows: list[dict] = []
    index = 0
    for g in range(0, len(episodes), per_file):
        group = list(enumerate(episodes))[g : g + per_file]
        fmt = {"chunk_index": (g // per_file) // CHUNKS_SIZE, "file_index": (g // per_file) % CHUNKS_SIZE,
               "episode_index": g, "episode_chunk": g // CHUNKS_SIZE}
        data_file = root / info["data_path"].format(**fmt)
        data_file.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(_frame_table(group, index, fps, tasks, image_keys), data_file)
        for key in video_keys:
            encode_video(root / info["video_path"].format(video_key=key, **fmt),
                         np.concatenate([e.frames[key] for _, e in group]), fps, codec, pix_fmt, crf)
        offset = 0
        for ep, e in group:
            n = len(e)
            row = {"episode_index": ep, "tasks": list(dict.fromkeys(e.task_list())), "length": n,
                   "data/chunk_index": fmt["chunk_index"], "data/file_index": fmt["file_index"],
                   "dataset_from_index": index, "dataset_to_index": index + n}
            for key in video_keys:
                row.update({f"videos/{key}/chunk_index": fmt["chunk_index"],
                            f"videos/{key}/file_index": fmt["file_index"],
                            f"videos/{key}/from_timestamp": offset / fps,
                            f"videos/{key}/to_timestamp": (offset + n) / fps})
            row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
            rows.append(row)
            index, offset = index + n, offset + n
    if v3:
        import pandas as pd  # lerobot writes tasks as a pandas table indexed by the task string

        pd.DataFrame({"task_index": list(tasks.values())}, index=list(tasks)).to_parquet(root / "meta" / "tasks.parquet")
        path = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(rows), path)
    else:
        (root / "meta" / "tasks.jsonl").write_text(
            "".join(json.dumps({"task_index": i, "task": t}) + "\n" for t, i in tasks.items()))
        (root / "meta" / "episodes.jsonl").write_text("".join(
            json.dumps({k: r[k] for k in ("episode_index", "tasks", "length")}) + "\n" for r in rows))
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    return root
