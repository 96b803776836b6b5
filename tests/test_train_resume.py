"""Training writes atomic checkpoints with the resolved config; --resume continues exactly."""

import pytest
import torch

from platform.benchmarks import finalize
from platform.checkpoint import latest_checkpoint, load_policy
from platform.config import load_config
from platform.train import train
from tests.fixtures.calvin_official import write_official_calvin_split

pytestmark = pytest.mark.slow


def _cfg(root, max_steps=6):
    return finalize(load_config(None, [
        "data.benchmark=calvin", f"data.calvin.path={root}", "data.calvin.use_cache=true",
        "model.image_size_static=32", "model.image_size_gripper=32", "model.mgf.image_size=32",
        "model.mgf.patch_size=8", "model.aug_shift_static=2", "model.aug_shift_gripper=2",
        f"train.max_steps={max_steps}", "train.batch_vis=4", "train.batch_lang=2",
        "train.checkpoint_every=3", "train.log_every=1", "train.warmup_steps=2",
    ]))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("calvin")
    write_official_calvin_split(root, image_size=32, gripper_size=32, validation=False)
    return root


def _weights(ckpt):
    return torch.load(ckpt / "policy.pt", map_location="cpu", weights_only=True)


def test_checkpoint_alone_rebuilds_the_policy(dataset, tmp_path):
    ckpt = train(_cfg(dataset, max_steps=3), tmp_path / "run")
    assert ckpt.name == "step_0000003" and latest_checkpoint(tmp_path / "run" / "checkpoints") == ckpt
    assert {p.name for p in ckpt.iterdir()} >= {"policy.pt", "config.yaml", "stats.json", "trainer.ckpt"}
    assert not list(ckpt.parent.glob(".tmp_*"))
    policy, cfg = load_policy(ckpt)
    assert cfg.train.max_steps == 3 and cfg.data.calvin.path == str(dataset)
    ema = _weights(ckpt)["ema"]
    for name, value in policy.state_dict().items():
        assert torch.equal(value, ema[name])


def test_resume_after_a_crash_matches_an_uninterrupted_run(dataset, tmp_path):
    straight = train(_cfg(dataset), tmp_path / "straight")

    def crash(metrics, step):
        if step == 4:
            raise RuntimeError("simulated crash at step 4")

    with pytest.raises(RuntimeError, match="simulated crash"):
        train(_cfg(dataset), tmp_path / "crashed", on_metrics=crash)
    assert latest_checkpoint(tmp_path / "crashed" / "checkpoints").name == "step_0000003"
    seen = []
    resumed = train(_cfg(dataset), tmp_path / "crashed", resume=True,
                    on_metrics=lambda m, s: seen.append(s))
    assert seen[0] == 4, "resumed training must continue at the step after the checkpoint"
    a, b = _weights(straight), _weights(resumed)
    for part in ("weights", "ema"):
        for name in a[part]:
            torch.testing.assert_close(b[part][name], a[part][name], rtol=0, atol=1e-6)


def test_train_cli_records_one_mlflow_run_with_config_and_checkpoint(dataset, tmp_path, mlflow_uri):
    from mlflow.tracking import MlflowClient

    from platform.train import main

    sets = ["data.benchmark=calvin", f"data.calvin.path={dataset}", "model.image_size_static=32",
            "model.image_size_gripper=32", "model.mgf.image_size=32", "model.mgf.patch_size=8",
            "train.max_steps=2", "train.batch_vis=2", "train.batch_lang=2", "train.log_every=1",
            f"tracking.uri={mlflow_uri}", "name=cli_run"]
    args = ["configs/playtable_smoke.yaml", "--no-eval", "--run-dir", str(tmp_path / "run")]
    assert main(args + [a for s in sets for a in ("--set", s)]) == 0
    run_id = (tmp_path / "run" / "mlflow_run_id").read_text().strip()
    client = MlflowClient(mlflow_uri)
    run = client.get_run(run_id)
    assert run.info.status == "FINISHED"
    assert run.data.params["train.max_steps"] == "2" and run.data.params["policy"] == "mdt"
    assert len(client.get_metric_history(run_id, "train/loss")) == 2
    assert {a.path for a in client.list_artifacts(run_id, "checkpoint")} == {
        "checkpoint/policy.pt", "checkpoint/config.yaml", "checkpoint/stats.json"}
    assert (tmp_path / "run" / "config.yaml").is_file()
