"""The LeRobot dataset format read with pyarrow: info.json, tasks, episodes, frame tables.

Layouts: docs/lerobot.md, "Dataset layout (v3.0)", "info.json", "Episodes metadata", "Tasks",
"Frame table columns" and "Version 2.1 differences". Every error names the file and the key.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"  # lerobot's statistics over the whole dataset (docs/lerobot.md)
V3_VERSIONS = ("v3.0",)
V2_VERSIONS = ("v2.1", "v2.0")  # v2.0 differs from v2.1 only in per-episode stats (not read)
CAMERA_DTYPES = ("video", "image")
BOOKKEEPING = ("timestamp", "frame_index", "episode_index", "index", "task_index")


class LeRobotFormatError(ValueError):
    """A LeRobot dataset lacks something the reader needs (the message names file and key)."""


@dataclass
class EpisodeRef:
    """Where one episode's frames live."""

    index: int
    length: int
    tasks: list[str]
    data_file: Path
    videos: dict[str, tuple[Path, float]] = field(default_factory=dict)  # key -> (mp4, start s)


@dataclass
class LeRobotMeta:
    """A dataset's metadata: info.json, the task strings and every episode's files."""

    root: Path
    info: dict
    tasks: dict[int, str]
    episodes: dict[int, EpisodeRef]

    @property
    def version(self) -> str:
        """The dataset's codebase_version."""
        return str(self.info["codebase_version"])

    @property
    def features(self) -> dict[str, dict]:
        """info.json's features."""
        return self.info["features"]

    def feature(self, key: str, kinds: tuple[str, ...], what: str, config_key: str) -> dict:
        """The feature `key` if its dtype is one of `kinds` (None: any non-camera dtype); else
        a LeRobotFormatError naming info.json, the config key and the features that would do."""
        ft = self.features.get(key)
        camera = ft is not None and ft.get("dtype") in CAMERA_DTYPES
        ok = ft is not None and (ft.get("dtype") in kinds if kinds else not camera)
        if not ok:
            fit = sorted(k for k, f in self.features.items() if k not in BOOKKEEPING
                         and ((f.get("dtype") in kinds) if kinds else f.get("dtype") not in CAMERA_DTYPES))
            found = "not in features" if ft is None else f"has dtype {ft.get('dtype')!r}"
            raise LeRobotFormatError(f"{self.root / INFO_PATH}: {what} feature {key!r} ({config_key}) "
                                     f"{found}; {what} features: {fit}")
        return ft


def _load_json(path: Path) -> dict:
    if not path.is_file():
        raise LeRobotFormatError(f"{path}: not found (is {path.parent.parent} a LeRobot dataset root?)")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise LeRobotFormatError(f"{path}: not valid JSON ({err})") from err


def read_vector_stats(root: Path, key: str) -> dict[str, np.ndarray] | None:
    """meta/stats.json's min, max, mean and std of vector feature `key` (float64 (d,) each), or
    None when the file is absent or does not hold `key`; an entry without them is an error."""
    path = root / STATS_PATH
    if not path.is_file():
        return None
    entry = _load_json(path).get(key)
    if entry is None:
        return None
    out = {}
    for name in ("min", "max", "mean", "std"):
        if name not in entry:
            raise LeRobotFormatError(f"{path}: {key!r} lacks {name!r} (has {sorted(entry)})")
        out[name] = np.asarray(entry[name], dtype=np.float64).reshape(-1)
    return out


def read_info(root: Path) -> dict:
    """meta/info.json, checked for the keys and the codebase version the reader needs."""
    path = root / INFO_PATH
    info = _load_json(path)
    for key in ("codebase_version", "fps", "features", "data_path"):
        if key not in info:
            raise LeRobotFormatError(f"{path}: missing key {key!r}")
    if info["codebase_version"] not in V3_VERSIONS + V2_VERSIONS:
        raise LeRobotFormatError(f"{path}: codebase_version {info['codebase_version']!r} is not "
                                 f"supported (supported: {V3_VERSIONS + V2_VERSIONS})")
    if not isinstance(info["features"], dict):
        raise LeRobotFormatError(f"{path}: 'features' must be a mapping")
    return info


def _jsonl(path: Path) -> list[dict]:
    if not path.is_file():
        raise LeRobotFormatError(f"{path}: not found")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as err:
                raise LeRobotFormatError(f"{path}:{n}: not valid JSON ({err})") from err
    return rows


def _need_columns(table, names: list[str], path: Path) -> None:
    missing = [n for n in names if n not in table.column_names]
    if missing:
        raise LeRobotFormatError(f"{path}: missing column(s) {missing} (has {table.column_names})")


def _read_tasks_parquet(path: Path) -> dict[int, str]:
    """tasks.parquet: the strings are a `task` column or the pandas index column."""
    import pyarrow.parquet as pq

    if not path.is_file():
        raise LeRobotFormatError(f"{path}: not found")
    table = pq.read_table(path)
    _need_columns(table, ["task_index"], path)
    names = [c for c in (table.schema.pandas_metadata or {}).get("index_columns", []) if isinstance(c, str)]
    text_col = "task" if "task" in table.column_names else next(
        (c for c in names + ["__index_level_0__"] if c in table.column_names), None)
    if text_col is None:
        raise LeRobotFormatError(f"{path}: no task-string column ('task' or the pandas index), "
                                 f"has {table.column_names}")
    idx = table.column("task_index").to_pylist()
    return {int(i): str(t) for i, t in zip(idx, table.column(text_col).to_pylist(), strict=True)}


def _video_keys(info: dict) -> list[str]:
    return [k for k, f in info["features"].items() if f.get("dtype") == "video"]


def _template(info: dict, key: str, path: Path) -> str:
    value = info.get(key)
    if not isinstance(value, str):
        raise LeRobotFormatError(f"{path}: {key!r} must be a path template, got {value!r}")
    return value


def _episodes_v3(root: Path, info: dict) -> dict[int, EpisodeRef]:
    """meta/episodes/chunk-*/file-*.parquet (v3.0)."""
    import pyarrow.parquet as pq

    files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not files:
        raise LeRobotFormatError(f"{root / 'meta' / 'episodes'}: no episodes parquet files")
    info_path = root / INFO_PATH
    data_tpl = _template(info, "data_path", info_path)
    vkeys = _video_keys(info)
    video_tpl = _template(info, "video_path", info_path) if vkeys else ""
    base = ["episode_index", "length", "tasks", "data/chunk_index", "data/file_index"]
    vcols = [f"videos/{k}/{c}" for k in vkeys for c in ("chunk_index", "file_index", "from_timestamp")]
    out: dict[int, EpisodeRef] = {}
    for path in files:
        table = pq.read_table(path, columns=[c for c in base + vcols if c in pq.read_schema(path).names])
        _need_columns(table, base + vcols, path)
        cols = {c: table.column(c).to_pylist() for c in base + vcols}
        for r, ep in enumerate(cols["episode_index"]):
            fmt = {"chunk_index": cols["data/chunk_index"][r], "file_index": cols["data/file_index"][r]}
            ref = EpisodeRef(int(ep), int(cols["length"][r]), list(cols["tasks"][r] or []),
                             root / data_tpl.format(**fmt))
            for k in vkeys:
                vfmt = {"video_key": k, "chunk_index": cols[f"videos/{k}/chunk_index"][r],
                        "file_index": cols[f"videos/{k}/file_index"][r]}
                ref.videos[k] = (root / video_tpl.format(**vfmt), float(cols[f"videos/{k}/from_timestamp"][r]))
            out[ref.index] = ref
    return out


def _episodes_v2(root: Path, info: dict) -> dict[int, EpisodeRef]:
    """meta/episodes.jsonl (v2.x): one data file and one video per episode, starting at 0 s."""
    path = root / "meta" / "episodes.jsonl"
    info_path = root / INFO_PATH
    data_tpl = _template(info, "data_path", info_path)
    vkeys = _video_keys(info)
    video_tpl = _template(info, "video_path", info_path) if vkeys else ""
    chunks = int(info.get("chunks_size", 1000))
    out: dict[int, EpisodeRef] = {}
    for n, row in enumerate(_jsonl(path), 1):
        for key in ("episode_index", "length"):
            if key not in row:
                raise LeRobotFormatError(f"{path}:{n}: missing key {key!r}")
        ep = int(row["episode_index"])
        fmt = {"episode_index": ep, "episode_chunk": ep // chunks}
        ref = EpisodeRef(ep, int(row["length"]), list(row.get("tasks") or []), root / data_tpl.format(**fmt))
        for k in vkeys:
            ref.videos[k] = (root / video_tpl.format(video_key=k, **fmt), 0.0)
        out[ep] = ref
    return out


def read_meta(root: str | Path) -> LeRobotMeta:
    """The metadata of the dataset at `root` (v3.0 or v2.x layout)."""
    root = Path(root)
    if not root.is_dir():
        raise LeRobotFormatError(f"{root}: LeRobot dataset root not found")
    info = read_info(root)
    if info["codebase_version"] in V3_VERSIONS:
        tasks = _read_tasks_parquet(root / "meta" / "tasks.parquet")
        episodes = _episodes_v3(root, info)
    else:
        tasks_path = root / "meta" / "tasks.jsonl"
        tasks = {int(r["task_index"]): str(r["task"]) for r in _jsonl(tasks_path)
                 if "task_index" in r and "task" in r}
        episodes = _episodes_v2(root, info)
    if not episodes:
        raise LeRobotFormatError(f"{root}: the dataset has no episodes")
    return LeRobotMeta(root, info, tasks, dict(sorted(episodes.items())))


def column_array(table, name: str, path: Path) -> np.ndarray:
    """A numeric column as (rows, dims): fixed-size or variable lists stacked, scalars (rows, 1)."""
    import pyarrow as pa

    col = table.column(name).combine_chunks()
    n = len(col)
    if pa.types.is_list(col.type) or pa.types.is_large_list(col.type) or pa.types.is_fixed_size_list(col.type):
        values = col.flatten().to_numpy(zero_copy_only=False)
        if n and values.size % n:
            raise LeRobotFormatError(f"{path}: column {name!r} has rows of different lengths")
        return values.reshape(n, -1) if n else values.reshape(0, 0)
    return col.to_numpy(zero_copy_only=False).reshape(n, 1)


def read_frames(meta: LeRobotMeta, episodes: list[int], vectors: list[str],
                images: list[str]) -> dict[int, dict[str, object]]:
    """Per episode: `timestamp` (n,), `task_index` (n,), each of `vectors` (n, d) and each of
    `images` (a list of n encoded images), rows in frame_index order; each file read once."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    by_file: dict[Path, list[int]] = {}
    for ep in episodes:
        by_file.setdefault(meta.episodes[ep].data_file, []).append(ep)
    need = ["episode_index", "frame_index", "timestamp", "task_index"] + vectors + images
    out: dict[int, dict[str, object]] = {}
    for path, eps in by_file.items():
        if not path.is_file():
            raise LeRobotFormatError(f"{path}: data file of episode(s) {eps} not found")
        table = pq.read_table(path, columns=[c for c in dict.fromkeys(need) if c in pq.read_schema(path).names])
        _need_columns(table, list(dict.fromkeys(need)), path)
        ep_col = table.column("episode_index").to_numpy()
        for ep in eps:
            rows = np.flatnonzero(ep_col == ep)
            part = table.take(rows)
            order = np.argsort(part.column("frame_index").to_numpy(), kind="stable")
            part = part.take(order)
            fi = part.column("frame_index").to_numpy()
            length = meta.episodes[ep].length
            if len(fi) != length or not np.array_equal(fi, np.arange(length)):
                raise LeRobotFormatError(f"{path}: episode {ep} has frame_index {fi[:3].tolist()}.. over "
                                         f"{len(fi)} rows; its episodes metadata says length {length}")
            rec: dict[str, object] = {
                "timestamp": part.column("timestamp").to_numpy().astype(np.float64),
                "task_index": part.column("task_index").to_numpy().astype(np.int64),
            }
            for name in vectors:
                rec[name] = column_array(part, name, path)
            for name in images:
                col = part.column(name)
                rec[name] = pc.struct_field(col, "bytes").to_pylist() if hasattr(col.type, "num_fields") \
                    else col.to_pylist()
            out[ep] = rec
    return out
