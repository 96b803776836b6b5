"""Write episodes as a LeRobot dataset (v3.0, or the older v2.1), following docs/lerobot.md,
"Dataset layout (v3.0)" and "Version 2.1 differences": info.json, tasks, episodes metadata,
parquet frame tables and one MP4 per camera and file (PyAV).

The tests build their datasets with it, and it converts any recorded episodes into the format.
The default codec, h264 with yuv420p frames, is one lerobot's tools decode and re-encode
(`lerobot-edit-dataset`); `**LOSSLESS` (libx264rgb, crf 0, rgb24) keeps every pixel, and
lerobot's own default is `codec="libsvtav1", pix_fmt="yuv420p", crf=30`. info.json records the
stream's codec and pixel format as lerobot does (read back from the written file).
Statistics are written in lerobot's layout (docs/lerobot.md, "Statistics"): per episode (v3.0:
`stats/<feature>/<stat>` columns of the episodes table; v2.1: meta/episodes_stats.jsonl) and
aggregated over the dataset (meta/stats.json), as lerobot's compute_stats.py computes them.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

CHUNKS_SIZE = 1000
LOSSLESS = {"codec": "libx264rgb", "pix_fmt": "rgb24", "crf": 0}  # decoded frames equal the written
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # lerobot's DEFAULT_QUANTILES, written as q01 .. q99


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


def probe_video(path: Path) -> tuple[str, str]:
    """(codec, pix_fmt) of the first video stream of `path`, as lerobot's get_video_info reads them."""
    import av

    with av.open(str(path)) as f:
        stream = f.streams.video[0]
        return stream.codec_context.codec.canonical_name, stream.codec_context.pix_fmt


def feature_stats(values: np.ndarray, camera: bool) -> dict[str, np.ndarray]:
    """lerobot's statistics of one feature over one episode: min, max, mean, std, count and the
    QUANTILES; a camera's per channel over all pixels, in [0, 1], shaped (3, 1, 1)."""
    n = len(values)
    x = (np.asarray(values, np.float64).reshape(-1, 3) / 255.0 if camera
         else np.asarray(values, np.float64).reshape(n, -1))
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([n])}
    for q in QUANTILES:  # lerobot: quantiles of fewer than 2 samples are the mean
        out[f"q{int(q * 100):02d}"] = np.quantile(x, q, axis=0) if len(x) >= 2 else out["mean"].copy()
    if camera:
        out = {k: v if k == "count" else v.reshape(3, 1, 1) for k, v in out.items()}
    return out


def aggregate_stats(per_episode: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """Dataset statistics from per-episode ones, as lerobot's aggregate_stats: min of mins, max of
    maxes, count-weighted mean, pooled variance, count-weighted quantiles."""
    out = {}
    for key in per_episode[0]:
        s = [ep[key] for ep in per_episode]
        counts = np.stack([x["count"] for x in s]).astype(np.float64)
        total = counts.sum(0)
        w = counts.reshape(len(s), *([1] * s[0]["mean"].ndim))
        mean = (np.stack([x["mean"] for x in s]) * w).sum(0) / total
        var = ((np.stack([x["std"] for x in s]) ** 2 + (np.stack([x["mean"] for x in s]) - mean) ** 2) * w).sum(0)
        out[key] = {"min": np.min([x["min"] for x in s], 0), "max": np.max([x["max"] for x in s], 0),
                    "mean": mean, "std": np.sqrt(var / total), "count": total.astype(np.int64)}
        for q in (k for k in s[0] if k.startswith("q")):
            out[key][q] = (np.stack([x[q] for x in s]) * w).sum(0) / total
    return out


def _as_lists(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, list]]:
    """Statistics as JSON (lerobot's serialize_dict: arrays -> nested lists)."""
    return {k: {n: np.asarray(v).tolist() for n, v in d.items()} for k, d in stats.items()}


def _hf_features(features: dict) -> dict:
    """The `datasets` Features (to_dict form) of the frame table columns, lerobot's
    get_hf_features_from_features: what the parquet's "huggingface" schema metadata holds."""
    out = {}
    for key, ft in features.items():
        if ft["dtype"] == "video":
            continue
        if ft["dtype"] == "image":
            out[key] = {"_type": "Image"}
        elif ft["shape"] == [1]:
            out[key] = {"dtype": ft["dtype"], "_type": "Value"}
        else:
            out[key] = {"feature": {"dtype": ft["dtype"], "_type": "Value"}, "length": ft["shape"][0],
                        "_type": "Sequence"}
    return out


def _episode_stats(e: Episode, ep: int, first_index: int, fps: int, task_index: dict[str, int]) -> dict:
    """Per-episode statistics of every feature (cameras, vectors, the bookkeeping columns)."""
    n = len(e)
    columns = {**{k: np.asarray(v, np.float32).reshape(n, -1) for k, v in e.vectors.items()},
               "timestamp": (np.arange(n) / fps).astype(np.float32), "frame_index": np.arange(n),
               "episode_index": np.full(n, ep), "index": first_index + np.arange(n),
               "task_index": np.array([task_index[t] for t in e.task_list()])}
    return {**{k: feature_stats(f, camera=True) for k, f in e.frames.items()},
            **{k: feature_stats(v, camera=False) for k, v in columns.items()}}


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
                          codec: str = "h264", pix_fmt: str = "yuv420p", crf: int = 18,
                          episodes_per_file: int = 1000, image_keys: tuple[str, ...] = ()) -> Path:
    """Write `episodes` (indices 0, 1, ...) under `root`; cameras in `image_keys` are stored as
    PNG images in the frame tables, the others as videos (`**LOSSLESS` for exact frames). v3.0
    puts `episodes_per_file` episodes in each data and video file. Returns `root`."""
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
    per_episode: list[dict] = []
    hf_meta = {b"huggingface": json.dumps({"info": {"features": _hf_features(features)}}).encode()}
    index = 0
    for g in range(0, len(episodes), per_file):
        group = list(enumerate(episodes))[g : g + per_file]
        fmt = {"chunk_index": (g // per_file) // CHUNKS_SIZE, "file_index": (g // per_file) % CHUNKS_SIZE,
               "episode_index": g, "episode_chunk": g // CHUNKS_SIZE}
        data_file = root / info["data_path"].format(**fmt)
        data_file.parent.mkdir(parents=True, exist_ok=True)
        table = _frame_table(group, index, fps, tasks, image_keys)
        pq.write_table(table.replace_schema_metadata(hf_meta), data_file)
        for key in video_keys:
            path = root / info["video_path"].format(video_key=key, **fmt)
            encode_video(path, np.concatenate([e.frames[key] for _, e in group]), fps, codec, pix_fmt, crf)
            # lerobot records the stream's codec and pixel format, not the encoder's name
            stream_codec, stream_pix_fmt = probe_video(path)
            features[key]["info"].update({"video.codec": stream_codec, "video.pix_fmt": stream_pix_fmt})
        offset = 0
        for ep, e in group:
            n = len(e)
            per_episode.append(_episode_stats(e, ep, index, fps, tasks))
            row = {"episode_index": ep, "tasks": list(dict.fromkeys(e.task_list())), "length": n,
                   "data/chunk_index": fmt["chunk_index"], "data/file_index": fmt["file_index"],
                   "dataset_from_index": index, "dataset_to_index": index + n}
            for key in video_keys:
                row.update({f"videos/{key}/chunk_index": fmt["chunk_index"],
                            f"videos/{key}/file_index": fmt["file_index"],
                            f"videos/{key}/from_timestamp": offset / fps,
                            f"videos/{key}/to_timestamp": (offset + n) / fps})
            row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
            row.update({f"stats/{k}/{n}": v for k, d in _as_lists(per_episode[-1]).items() for n, v in d.items()})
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
        (root / "meta" / "episodes_stats.jsonl").write_text("".join(
            json.dumps({"episode_index": r["episode_index"], "stats": _as_lists(st)}) + "\n"
            for r, st in zip(rows, per_episode, strict=True)))
    (root / "meta" / "stats.json").write_text(json.dumps(_as_lists(aggregate_stats(per_episode)), indent=4))
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    return root
