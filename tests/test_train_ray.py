"""Data-parallel training on Ray Train (issue 15): config fields, batch and randomness sharding,
CLA over gathered negatives, 2 workers x B/2 against 1 worker x B, a SIGKILLed worker, resuming
at another world size, and a sweep of data-parallel trials. Everything real: a local Ray, gloo
on the CPU, Lightning, an MLflow SQLite store."""

from __future__ import annotations

import json
import os
import shutil
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from platform.config import ConfigError, dump_yaml, from_yaml, load_config
from platform.data.batching import shard_batch, shard_rows

# --- config ---------------------------------------------------------------------------------


def test_train_fields_defaults_and_validation():
    tc = load_config(None).train
    assert (tc.num_workers, tc.loader_workers, tc.use_gpu, tc.resources_per_worker, tc.strategy,
            tc.max_failures) == (1, 0, False, {}, "ddp", 2)
    cfg = load_config(None, ["train.num_workers=4", "train.use_gpu=true", "train.resources_per_worker={CPU: 8, GPU: 1}"])
    assert cfg.train.num_workers == 4 and cfg.train.resources_per_worker == {"CPU": 8, "GPU": 1}
    with pytest.raises(ConfigError, match=r"train\.num_workers.*train\.loader_workers"):
        load_config(None, ["train.num_workers=0"])  # the old DataLoader default names the new key
    with pytest.raises(ConfigError, match=r"train\.batch_vis \(32.*must divide by train\.num_workers \(3\)"):
        load_config(None, ["train.num_workers=3"])
    # checked on the final values, whatever order the layers set them in
    assert load_config(None, ["train.num_workers=3", "train.batch_vis=30", "train.batch_lang=30"]).train.num_workers == 3
    with pytest.raises(ConfigError, match="strategy"):
        load_config(None, ["train.strategy=fsdp"])
    with pytest.raises(ConfigError, match="resources_per_worker"):
        load_config(None, ["train.resources_per_worker={CPU: -1}"])


def test_a_config_resolved_before_ray_train_keeps_its_dataloader_workers():
    new = dump_yaml(load_config(None))
    data = __import__("yaml").safe_load(new)
    old_train = {k: v for k, v in data["train"].items()
                 if k not in ("loader_workers", "use_gpu", "resources_per_worker", "strategy", "max_failures")}
    old_train["num_workers"] = 3  # what a checkpoint's config.yaml of that time says
    cfg = from_yaml(__import__("yaml").safe_dump({**data, "train": old_train}))
    assert (cfg.train.loader_workers, cfg.train.num_workers) == (3, 1)


# --- sharding -------------------------------------------------------------------------------


def test_shard_rows_cut_each_part_into_equal_consecutive_slices():
    full = {"vis": {"a": np.arange(8), "t": [f"v{i}" for i in range(8)]},
            "lang": {"a": np.arange(4) + 100, "t": [f"l{i}" for i in range(4)]}}
    parts = [shard_batch(full, r, 4) for r in range(4)]
    for key in ("vis", "lang"):
        assert np.concatenate([p[key]["a"] for p in parts]).tolist() == full[key]["a"].tolist()
        assert sum((p[key]["t"] for p in parts), []) == full[key]["t"]
    assert parts[1]["vis"]["a"].tolist() == [2, 3] and parts[1]["lang"]["t"] == ["l1"]
    assert shard_batch({"vis": full["vis"], "lang": None}, 0, 2)["lang"] is None
    with pytest.raises(ValueError, match="evenly"):
        shard_rows(full["vis"], 0, 3)


def test_per_sample_draws_on_two_ranks_are_the_one_process_draws():
    """Noise levels, image shifts, MGF masks and action noise: each rank's rows of the global draw."""
    from models.diffusion.action_diffusion import training_sigmas
    from models.diffusion.config import DiffusionConfig
    from models.encoders.resnet import random_shift
    from models.mdt.mgf import MGFHead
    from models.sharding import SampleShard, per_sample, sample_shard

    dcfg, head = DiffusionConfig(), MGFHead(16, 32, 8, 16, 1, 2, 2, 0.5, True)
    images = torch.rand(6, 3, 8, 8)
    noise_draw = lambda k, gen: torch.randn(k, 3, generator=gen) if gen else torch.randn(6, 3)  # noqa: E731

    def draws(n_all: int, rows: torch.Tensor | slice = slice(None)) -> list[torch.Tensor]:
        return [training_sigmas(dcfg, n_all), random_shift(images[rows], 2), head.random_mask(n_all, "cpu"),
                per_sample(noise_draw, n_all)]

    seed = 7 * 1_000_003 + 3
    torch.manual_seed(seed)
    full = draws(6)  # one process: vis rows 0-3, lang rows 4-5
    for rank, rows in ((0, [0, 1, 4]), (1, [2, 3, 5])):
        torch.manual_seed(12345)  # the global generator is not what a shard draws from
        with sample_shard(SampleShard([4, 2], rank, 2, seed)):
            local = draws(3, torch.tensor(rows))
        for mine, whole in zip(local, full, strict=True):
            assert torch.equal(mine, whole[rows])
    with pytest.raises(ValueError, match="matches no part"), sample_shard(SampleShard([4, 2], 0, 2, seed)):
        training_sigmas(dcfg, 5)


# --- CLA over gathered negatives ----------------------------------------------------------------


def _cla_rank(rank: int, world: int, port: int, out: str) -> None:
    import torch.distributed as dist

    from models.mdt.cla import CLAHead

    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    torch.manual_seed(0)
    proj, head = torch.nn.Linear(5, 8), CLAHead(0.07)
    x_img, x_lang = torch.randn(8, 5), torch.randn(8, 5)
    rows = slice(rank * 8 // world, (rank + 1) * 8 // world)
    loss = head(proj(x_img[rows]), proj(x_lang[rows]))
    loss.backward()
    grads = [p.grad for p in [*proj.parameters(), *head.parameters()]]
    for g in grads:  # what DDP does: the mean over the ranks
        dist.all_reduce(g)
        g /= world
    local = CLAHead(0.07, distributed_negatives=False)(proj(x_img[rows]), proj(x_lang[rows]))
    torch.save({"loss": loss.detach(), "grads": grads, "local": local.detach()}, f"{out}.{rank}")
    dist.destroy_process_group()


@pytest.mark.slow
def test_cla_with_gathered_negatives_equals_the_one_process_loss_and_gradients(tmp_path):
    import socket

    import torch.multiprocessing as mp

    from models.mdt.cla import CLAHead

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = str(tmp_path / "cla")
    mp.spawn(_cla_rank, args=(2, port, out), nprocs=2, join=True)
    torch.manual_seed(0)
    proj, head = torch.nn.Linear(5, 8), CLAHead(0.07)
    x_img, x_lang = torch.randn(8, 5), torch.randn(8, 5)
    loss = head(proj(x_img), proj(x_lang))  # one process, the whole batch: 8 x 8 logits
    loss.backward()
    ranks = [torch.load(f"{out}.{r}", weights_only=True) for r in range(2)]
    for r in ranks:
        torch.testing.assert_close(r["loss"], loss.detach(), rtol=0, atol=1e-6)
        for g, p in zip(r["grads"], [*proj.parameters(), *head.parameters()], strict=True):
            torch.testing.assert_close(g, p.grad, rtol=0, atol=1e-6)
    assert abs(float(ranks[0]["local"]) - float(loss.detach())) > 1e-3  # 4 x 4 logits: another loss


# --- Ray Train runs -----------------------------------------------------------------------------

TINY = ["data.benchmark=calvin", "model.image_size_static=32", "model.image_size_gripper=32",
        "model.mgf.image_size=32", "model.mgf.patch_size=8", "model.aug_shift_static=2",
        "model.aug_shift_gripper=2", "train.batch_vis=4", "train.batch_lang=2", "train.warmup_steps=2",
        "train.num_threads=1", "train.log_every=1", "train.max_steps=8", "train.checkpoint_every=2",
        # the tolerance below assumes this rate (the smoke preset now trains at 2e-3)
        "train.lr=3e-4"]
SMOKE = "configs/playtable_smoke.yaml"  # the smoke preset
ATOL = 1e-5  # fp32, after 8 AdamW steps at lr <= 3e-4 (one step moves a weight by up to ~3e-4)


@pytest.fixture(scope="module")
def calvin(tmp_path_factory) -> Path:
    from tests.fixtures.calvin_official import write_official_calvin_split

    root = tmp_path_factory.mktemp("calvin")
    write_official_calvin_split(root, image_size=32, gripper_size=32, validation=False)
    return root


def _weights(ckpt: Path) -> dict:
    return torch.load(ckpt / "policy.pt", map_location="cpu", weights_only=True)


def _assert_same_weights(a: dict, b: dict) -> float:
    worst = 0.0
    for part in ("weights", "ema"):
        for name, value in a[part].items():
            torch.testing.assert_close(b[part][name], value, rtol=0, atol=ATOL, msg=f"{part} {name}")
            if value.dtype.is_floating_point:
                worst = max(worst, float((b[part][name] - value).abs().max()))
    return worst


def test_the_process_that_starts_a_gang_never_imports_lightning():
    """Only the workers train: the driver (a sweep trial, `platform.train`) imports what
    `train` and `fit_on_ray` import, except on the NaN path, and that must not pull in lightning
    (5-7 s of CPU per process here). The imports are read from the functions themselves."""
    import ast
    import subprocess
    import sys

    import platform.train as train_mod
    import platform.train_ray as train_ray

    wanted = {"platform.train", "platform.train_ray"}
    for mod, fn in ((train_mod, "train"), (train_ray, "fit_on_ray")):
        tree = ast.parse(Path(mod.__file__).read_text())
        (node,) = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == fn]
        branches = {id(x) for n in ast.walk(node) if isinstance(n, ast.If) for x in ast.walk(n)}
        for n in ast.walk(node):  # imports under an `if` (the NaN branch) may need lightning
            if isinstance(n, ast.ImportFrom) and id(n) not in branches:
                wanted.add(n.module)
            elif isinstance(n, ast.Import) and id(n) not in branches:
                wanted.update(a.name for a in n.names)
    assert {"ray.train.torch", "platform.checkpoint", "platform.cluster"} <= wanted
    code = ("import importlib, sys\n"
            f"for m in {sorted(wanted)!r}: importlib.import_module(m)\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('lightning', 'pytorch_lightning')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[]", out.stdout[-500:]


@pytest.mark.slow
def test_two_workers_equal_one_survive_a_killed_worker_and_resume_on_one(calvin, tmp_path, mlflow_uri, ray_local):
    from mlflow.tracking import MlflowClient

    from platform.benchmarks import finalize
    from platform.checkpoint import latest_checkpoint, load_policy
    from platform.train import main, train

    sets = TINY + [f"data.calvin.path={calvin}"]
    single: dict[int, dict] = {}
    one = train(finalize(load_config(SMOKE, sets)), tmp_path / "one",  # 1 worker x B, in this process
                on_metrics=lambda m, s: single.setdefault(s, m))

    run_dir = tmp_path / "two"
    starts = run_dir / "ddp" / "starts.jsonl"
    killed: list[int] = []

    def kill_rank1_after_the_first_checkpoint() -> None:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 600 and not killed:
            if (run_dir / "checkpoints" / "LATEST").is_file() and starts.is_file():
                rank1 = [json.loads(x) for x in starts.read_text().splitlines() if '"rank": 1' in x]
                if rank1:
                    os.kill(rank1[0]["pid"], signal.SIGKILL)
                    killed.append(rank1[0]["pid"])
            time.sleep(0.05)

    watcher = threading.Thread(target=kill_rank1_after_the_first_checkpoint, daemon=True)
    watcher.start()
    args = [SMOKE, "--no-eval", "--run-dir", str(run_dir)]
    for s in sets + ["train.num_workers=2", f"tracking.uri={mlflow_uri}", "name=ddp_run"]:
        args += ["--set", s]
    assert main(args) == 0
    watcher.join(5)
    assert killed, "the watcher never saw a checkpoint and a rank-1 worker"

    # the gang was restarted once, from a checkpoint, with a new rank-1 process
    records = [json.loads(x) for x in starts.read_text().splitlines()]
    rank1 = [r["pid"] for r in records if r["rank"] == 1]
    assert len(rank1) == 2 and rank1[0] == killed[0] != rank1[1]
    assert [r["from"] for r in records[:2]] == [None, None]  # the first start: a fresh run
    assert all(r["restart"] for r in records[2:]) and {r["from"] for r in records[2:]} <= {"step_0000002", "step_0000004", "step_0000006"}
    assert len({r["from"] for r in records[2:]}) == 1  # both ranks resumed from the same checkpoint

    final = latest_checkpoint(run_dir / "checkpoints")
    assert final.name == "step_0000008" and one.name == "step_0000008"
    worst = _assert_same_weights(_weights(one), _weights(final))  # 2 workers x B/2 == 1 worker x B
    print(f"2 x B/2 vs 1 x B after 8 steps (with a restart): max |diff| {worst:.2e} (tolerance {ATOL})")
    digests = json.loads((run_dir / "ddp" / "ema_digests.json").read_text())
    assert digests["world"] == 2 and len(set(digests["digests"])) == 1  # the same EMA bytes on every rank
    policy, cfg = load_policy(final)
    assert cfg.train.num_workers == 2 and sum(p.numel() for p in policy.parameters()) > 0

    # MLflow, written by this process only: every step once, no gap, none twice
    client = MlflowClient(mlflow_uri)
    run_id = (run_dir / "mlflow_run_id").read_text().strip()
    assert client.get_run(run_id).info.status == "FINISHED"
    for key in ("train/loss", "train/loss_cla", "train/lr"):
        assert sorted(m.step for m in client.get_metric_history(run_id, key)) == list(range(1, 9)), key
    # the CLA loss over negatives gathered from both ranks is the one process's, step by step
    for key in ("train/loss_cla", "train/loss_sm", "train/loss"):
        history = {m.step: m.value for m in client.get_metric_history(run_id, key)}
        for step, value in history.items():
            assert value == pytest.approx(single[step][key], abs=1e-5), (key, step)

    # --resume at another world size: the 2-worker run's step-6 checkpoint, continued by one process
    moved = tmp_path / "resumed"
    shutil.copytree(run_dir / "checkpoints" / "step_0000006", moved / "checkpoints" / "step_0000006")
    (moved / "checkpoints" / "LATEST").write_text("step_0000006\n")
    seen: list[int] = []
    resumed = train(finalize(load_config(SMOKE, sets)), moved, resume=True, on_metrics=lambda m, s: seen.append(s))
    assert seen[0] == 7 and resumed.name == "step_0000008"
    _assert_same_weights(_weights(one), _weights(resumed))


@pytest.mark.slow
def test_a_sweep_of_two_trials_with_two_workers_each_runs_to_the_end(tmp_path, mlflow_uri, ray_local):
    import yaml
    from mlflow.tracking import MlflowClient

    from platform.sweep.cli import main as sweep_main

    spec = {"name": "ddp_mask", "base": SMOKE, "metric": {"name": "eval/avg_len", "mode": "max"},
            "search": {"algorithm": "grid", "seeds": [0]},
            "params": {"model.mgf.mask_ratio": {"grid": [0.5, 1.0]}}}
    path = tmp_path / "ddp.yaml"
    path.write_text(yaml.safe_dump(spec))
    sets = ["env.image_size_static=32", "env.image_size_gripper=32", "model.image_size_static=32",
            "model.image_size_gripper=32", "model.mgf.image_size=32", "model.mgf.patch_size=8",
            "model.aug_shift_static=2", "model.aug_shift_gripper=2", "data.collect.frames_train=300",
            "data.collect.lang_fraction=0.05", "train.max_steps=4", "train.batch_vis=4",
            "train.batch_lang=2", "train.log_every=2", "train.checkpoint_every=2", "eval.num_chains=2",
            "eval.max_steps_per_task=20", "train.num_workers=2",
            f"data.root={tmp_path / 'data'}", f"output_dir={tmp_path / 'runs'}", f"tracking.uri={mlflow_uri}"]
    assert sweep_main([str(path)] + [a for s in sets for a in ("--set", s)]) == 0
    (sweep_dir,) = (tmp_path / "runs" / "sweeps" / "ddp_mask").glob("playtable_smoke_*")
    rows = json.loads((sweep_dir / "results.json").read_text())["rows"]
    assert sorted(r["params"]["model.mgf.mask_ratio"] for r in rows) == [0.5, 1.0]
    assert all("eval/avg_len" in r["metrics"] for r in rows)
    spans = []
    for trial in sorted((sweep_dir / "trials").iterdir()):  # each trial: one gang of 2 workers
        starts = [json.loads(x) for x in (trial / "ddp" / "starts.jsonl").read_text().splitlines()]
        assert sorted(r["rank"] for r in starts) == [0, 1] and {r["world"] for r in starts} == {2}
        assert (trial / "checkpoints" / "step_0000004" / "policy.pt").is_file()
        spans.append((min(r["ts"] for r in starts), (trial / "result.json").stat().st_mtime))
    (a0, a1), (b0, b1) = sorted(spans)
    assert a1 <= b0, "2 cores hold one gang of 2 workers: the trials ran one after the other"

    client = MlflowClient(mlflow_uri)
    exp = client.get_experiment_by_name("mdt")
    parent_id = (sweep_dir / "mlflow_parent_run_id").read_text().strip()
    assert client.get_run(parent_id).info.status == "FINISHED"
    children = client.search_runs([exp.experiment_id], f"tags.mlflow.parentRunId = '{parent_id}'")
    assert len(children) == 2
    for child in children:
        assert child.info.status == "FINISHED" and child.data.params["train.num_workers"] == "2"
        assert "eval/avg_len" in child.data.metrics
        assert sorted(m.step for m in client.get_metric_history(child.info.run_id, "train/loss")) == [2, 4]
        assert {"config.yaml", "checkpoint"} <= {a.path for a in client.list_artifacts(child.info.run_id)}
