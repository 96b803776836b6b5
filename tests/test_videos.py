"""Rollout videos: chains recorded by their worker, captioned and encoded as MP4 (or GIF where no
encoder is present); recording changes no outcome and survives a worker lost at the chain's end."""

from __future__ import annotations

import numpy as np
import pytest

from platform import video
from platform.config import ConfigError, load_config
from platform.eval.chains import generate_chains
from platform.eval.multi_env import MultiEnvPool
from platform.eval.protocol import run_chains
from platform.eval.workers import WorkerPool
from platform.evaluate import write_videos
from tests.test_eval_protocol import CHUNK, ENV, ExpertWorker, zero_policy

FPS = 15  # write_videos' default: each outcome is held fps // 2 frames


def _run(pool, chains, record: int, max_steps: int = 40) -> dict:
    try:
        return run_chains(chains, pool, zero_policy, CHUNK, lambda t: f"please {t}", max_steps, 10,
                          seed=0, progress=False, record_chains=record)
    finally:
        pool.close()


def _decode(path) -> list[np.ndarray]:
    import av

    with av.open(str(path)) as container:
        return [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]


def test_a_recorded_chain_decodes_to_its_steps_plus_outcome_frames_with_the_caption_drawn(tmp_path):
    chains = generate_chains(2, 2, seed=2)
    out = _run(WorkerPool(lambda: (ENV,), 1, use_ray=False, worker_cls=ExpertWorker), chains, record=1)
    (rec,) = out["videos"]  # chain 0 only
    steps = sum(s for _, _, s in out["chains"][0]["log"])
    assert rec["chain"] == 0 and rec["frames"].shape == (steps, 32, 32, 3)
    assert [t for t, _, _ in rec["segments"]] == [f"please {t}" for t, _, _ in out["chains"][0]["log"]]

    (path,) = write_videos(out["videos"], tmp_path / "videos", "mp4", FPS)
    assert path.name == "chain_000.mp4"
    frames = _decode(path)
    assert len(frames) == steps + len(rec["segments"]) * (FPS // 2)
    assert frames[0].shape == (128, 128, 3)  # 32 px enlarged 4x so the text is legible
    raw = video.upscale(rec["frames"][0], 128).astype(float)
    diff = np.abs(frames[0].astype(float) - raw).mean(axis=(1, 2))  # per row
    assert diff[:12].mean() > 40  # the caption's band
    assert diff[48:80].mean() < 15  # the scene itself, up to compression


def test_without_an_mp4_encoder_auto_writes_a_readable_gif(tmp_path, monkeypatch):
    from PIL import Image

    monkeypatch.setattr(video, "mp4_codec", lambda: None)
    assert video.resolve_format("auto") == "gif"
    with pytest.raises(ValueError, match="'mp4'"):
        video.resolve_format("mp4")
    frames = np.random.default_rng(0).integers(0, 255, (6, 30, 30, 3), dtype=np.uint8)
    videos = [{"chain": 3, "frames": frames, "segments": [("open the drawer", True, 4), ("push", False, 2)]}]
    (path,) = write_videos(videos, tmp_path, "auto", FPS)
    assert path.name == "chain_003.gif"
    with Image.open(path) as gif:
        assert gif.size == (150, 150) and gif.n_frames >= 6


def test_record_chains_and_video_format_are_validated():
    with pytest.raises(ConfigError, match="record_chains"):
        load_config("configs/playtable_smoke.yaml", ["eval.record_chains=-1"])
    with pytest.raises(ConfigError, match="video_format"):
        load_config("configs/playtable_smoke.yaml", ["eval.video_format=avi"])
    with pytest.raises(ValueError, match="segments cover 3 frames"):
        video.captioned_frames(np.zeros((2, 8, 8, 3), np.uint8), [video.Segment("x", 3, True)])


class LosesFramesOnce(WorkerPool):
    """An in-process pool whose worker "crashes" at the first take_frames (as a Ray actor would)."""

    lost = False

    def call(self, calls):
        for w, method, _ in calls:
            if method == "take_frames" and not self.lost:
                self.lost = True
                self.restarts += 1
                self.workers[w] = self._new()
                rest = [c for c in calls if c[0] != w]
                return super().call(rest)[0], [w]
        return super().call(calls)


def test_a_chain_whose_worker_dies_at_its_end_is_rerun_and_its_recording_restarts():
    chains = generate_chains(3, 2, seed=1)
    clean = _run(WorkerPool(lambda: (ENV,), 2, use_ray=False, worker_cls=ExpertWorker), chains, record=3)
    lossy = _run(LosesFramesOnce(lambda: (ENV,), 2, use_ray=False, worker_cls=ExpertWorker), chains, record=3)
    assert lossy["metrics"]["eval/worker_restarts"] == 1
    assert lossy["chains"] == clean["chains"]
    for a, b in zip(clean["videos"], lossy["videos"], strict=True):
        assert a["segments"] == b["segments"]
        np.testing.assert_array_equal(a["frames"], b["frames"])


def test_recording_through_several_envs_per_actor_changes_no_outcome():
    chains = generate_chains(2, 2, seed=4)
    plain = _run(WorkerPool(lambda: (ENV,), 2, use_ray=False, worker_cls=ExpertWorker), chains, record=0)
    recorded = _run(MultiEnvPool(lambda: (ENV,), 1, False, 2, worker_cls=ExpertWorker), chains, record=1)
    assert plain["videos"] == [] and [v["chain"] for v in recorded["videos"]] == [0]
    assert recorded["chains"] == plain["chains"]  # final robot states included
    for v, d in zip(recorded["videos"], recorded["chains"], strict=False):
        assert len(v["frames"]) == sum(s for _, _, s in d["log"])


@pytest.mark.slow
def test_an_evaluation_records_one_chain_and_scores_as_without_recording(tmp_path, torch_one_thread):
    import torch

    from models.registry import build_policy
    from platform.benchmarks import finalize
    from platform.evaluate import evaluate_policy

    def evaluate(record: int, videos) -> dict:
        cfg = finalize(load_config("configs/playtable_smoke.yaml", [
            "eval.num_chains=2", "eval.max_steps_per_task=20", "eval.num_workers=2",
            f"eval.record_chains={record}"]))
        torch.manual_seed(0)
        return evaluate_policy(build_policy(cfg.policy, cfg.model), cfg, use_ray=False, video_dir=videos)

    plain = evaluate(0, tmp_path / "none")
    recorded = evaluate(1, tmp_path / "videos")
    assert recorded == {**plain, "eval/wall_s": recorded["eval/wall_s"]}
    assert not (tmp_path / "none").exists()
    (path,) = (tmp_path / "videos").iterdir()
    assert path.name == "chain_000." + video.resolve_format("auto")
    frames = _decode(path) if path.suffix == ".mp4" else None
    steps = sum(s for _, _, s in recorded["details"][0]["log"])
    assert frames is None or (len(frames) == steps + FPS // 2 and frames[0].shape == (192, 192, 3))


@pytest.mark.slow
def test_ray_actors_with_several_envs_record_through_a_crash(ray_local):
    chains = generate_chains(4, 2, seed=2)
    calls = {"n": 0}
    pool = MultiEnvPool(lambda: (ENV,), 2, True, 2, worker_cls=ExpertWorker, max_restarts=2)

    def act(obs, texts, noise):
        calls["n"] += 1
        if calls["n"] == 15:
            pool.kill_for_test(0)  # actor 0: environments 0 and 1, mid-recording
        return zero_policy(obs, texts, noise)

    try:
        crashed = run_chains(chains, pool, act, CHUNK, lambda t: f"please {t}", 40, 10, seed=0, progress=False, record_chains=4)
    finally:
        pool.close()
    local = _run(MultiEnvPool(lambda: (ENV,), 2, False, 2, worker_cls=ExpertWorker), chains, record=4)
    assert crashed["metrics"]["eval/worker_restarts"] == 1
    assert crashed["chains"] == local["chains"]
    for a, b in zip(local["videos"], crashed["videos"], strict=True):
        assert a["chain"] == b["chain"] and a["segments"] == b["segments"]
        np.testing.assert_array_equal(a["frames"], b["frames"])  # a rerun chain's recording restarted
