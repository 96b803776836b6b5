"""The project's LeRobot writer writes what lerobot's tools need: the stream's codec and pixel
format in info.json, per-episode and dataset statistics in lerobot's layout, and for v2.1
meta/episodes_stats.jsonl and the parquet "huggingface" schema metadata."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("av")
pq = pytest.importorskip("pyarrow.parquet")

from platform.data.lerobot_writer import LOSSLESS, Episode, write_lerobot_dataset  # noqa: E402

STAT_KEYS = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}


def episodes() -> list[Episode]:
    """Three episodes of different lengths, action[0] in 300..303 and action[1] in 0..371."""
    out = []
    for e, n in enumerate((8, 12, 5)):
        k = np.arange(n) / (n - 1)
        cams = {"observation.images.top": np.full((n, 16, 16, 3), 40 * e, np.uint8),
                "observation.images.wrist": np.full((n, 16, 16, 3), 200, np.uint8)}
        action = np.stack([300 + 3 * k, 371 * k ** 2], 1)
        out.append(Episode(cams, {"action": action, "observation.state": action[:, :1] * 0 + e}, f"task {e % 2}"))
    return out


def test_info_json_records_the_streams_codec_and_pixel_format_not_the_encoders(tmp_path: Path) -> None:
    default = json.loads((write_lerobot_dataset(tmp_path / "a", episodes()) / "meta/info.json").read_text())
    video = default["features"]["observation.images.top"]["info"]
    assert (video["video.codec"], video["video.pix_fmt"]) == ("h264", "yuv420p")
    lossless = json.loads((write_lerobot_dataset(tmp_path / "b", episodes(), **LOSSLESS) / "meta/info.json").read_text())
    video = lossless["features"]["observation.images.top"]["info"]
    assert video["video.codec"] == "h264" and video["video.pix_fmt"] != "rgb24"  # the stream's (gbrp)


def test_stats_json_and_the_per_episode_columns_hold_lerobots_statistics(tmp_path: Path) -> None:
    eps = episodes()
    root = write_lerobot_dataset(tmp_path / "ds", eps, episodes_per_file=2)
    stats = json.loads((root / "meta/stats.json").read_text())
    assert {"action", "observation.state", "observation.images.top", "timestamp", "frame_index",
            "episode_index", "index", "task_index"} <= set(stats)
    allact = np.concatenate([e.vectors["action"] for e in eps]).astype(np.float32).astype(np.float64)
    a = stats["action"]
    assert set(a) == STAT_KEYS and a["count"] == [len(allact)]
    np.testing.assert_allclose(a["min"], allact.min(0))
    np.testing.assert_allclose(a["max"], allact.max(0))
    np.testing.assert_allclose(a["mean"], allact.mean(0), rtol=1e-12)
    np.testing.assert_allclose(a["std"], allact.std(0), rtol=1e-9)  # pooled over the episodes
    assert a["min"][0] <= a["q01"][0] <= a["q50"][0] <= a["q99"][0] <= a["max"][0]
    top = stats["observation.images.top"]  # per channel, in [0, 1], shaped (3, 1, 1)
    assert np.asarray(top["mean"]).shape == (3, 1, 1)
    np.testing.assert_allclose(np.asarray(top["max"]).ravel(), [80 / 255] * 3)
    table = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [r["stats/action/count"] for r in table] == [[8], [12], [5]]
    for row, e in zip(table, eps, strict=True):
        act = e.vectors["action"].astype(np.float32)
        np.testing.assert_allclose(row["stats/action/max"], act.max(0))
        np.testing.assert_allclose(row["stats/action/mean"], act.mean(0), rtol=1e-6)
        assert set(k.split("/")[-1] for k in row if k.startswith("stats/action/")) == STAT_KEYS


def test_v21_output_has_episodes_stats_and_the_huggingface_schema_metadata(tmp_path: Path) -> None:
    root = write_lerobot_dataset(tmp_path / "v21", episodes(), version="v2.1", image_keys=("observation.images.wrist",))
    rows = [json.loads(line) for line in (root / "meta/episodes_stats.jsonl").read_text().splitlines()]
    assert [r["episode_index"] for r in rows] == [0, 1, 2]
    assert rows[1]["stats"]["action"]["count"] == [12] and set(rows[1]["stats"]["action"]) == STAT_KEYS
    meta = pq.read_schema(root / "data/chunk-000/episode_000000.parquet").metadata
    features = json.loads(meta[b"huggingface"])["info"]["features"]
    assert features["observation.images.wrist"] == {"_type": "Image"}
    assert features["action"] == {"feature": {"dtype": "float32", "_type": "Value"}, "length": 2, "_type": "Sequence"}
    assert features["index"] == {"dtype": "int64", "_type": "Value"}
    assert "observation.images.top" not in features  # videos are not parquet columns
