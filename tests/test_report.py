"""The report: tables beside the paper's numbers, plots, and a page that headless Chromium renders."""

import subprocess

import pytest
import yaml

from platform.benchmarks.calvin_chains import chain_metrics
from platform.config import load_config
from platform.pipeline.compare import compare_stages
from platform.pipeline.report import write_report
from platform.pipeline.spec import load_pipeline
from platform.tracking import Tracker
from tests.fixtures.mlflow_ui import chromium


def _night(tracker, stage, values, pipeline="rep"):
    night = tracker.start_run(f"pipeline-{pipeline}", tags={"kind": "pipeline", "pipeline": pipeline,
                                                           "code_version": "abc123"})
    for seed, value in enumerate(values):
        run = tracker.start_run(f"{stage}-seed{seed}", parent_run_id=night, tags={
            "kind": "pipeline_seed", "pipeline": pipeline, "stage": stage, "seed": str(seed),
            "pipeline_run_id": night, "config_digest": "d", "policy": "mdt"})
        for step in (10, 20, 30):
            tracker.log_metrics(run, {"train/loss": 1.0 / step + seed * 0.01}, step)
        tracker.log_metrics(run, {"eval/avg_len": value, "eval/sr_1": value / 2}, 30)
        tracker.end_run(run)
    tracker.end_run(night)
    return night


@pytest.fixture
def report(tmp_path, mlflow_uri):
    path = tmp_path / "rep.yaml"
    path.write_text(yaml.safe_dump({"name": "rep", "stages": [
        {"name": "mdt", "kind": "train", "config": "configs/playtable_smoke.yaml",
         "paper": {"table": "tab: MDTV ssl abalations", "where": {"method": "MDT", "cla": True, "mgf": True}}},
        {"name": "compare", "kind": "compare", "inputs": {"runs": ["mdt.metrics"]}},
    ]}))
    spec = load_pipeline(path)
    tracker = Tracker(mlflow_uri, "rep")
    for values in ([1.0, 1.1], [1.05, 0.95]):
        _night(tracker, "mdt", values)
    tonight = _night(tracker, "mdt", [0.4, 0.5])
    chains = chain_metrics(load_config("configs/playtable_smoke.yaml"))  # what the stages look up
    compare = compare_stages(tracker, "rep", tonight, ["mdt"], spec, {"min_band": 0.1},
                             {chains.primary: chains.mode})
    html, md = write_report(tracker, spec, tonight, ["mdt"], compare, tmp_path / "out", {}, list(chains.table))
    return html, md


def test_report_puts_our_numbers_beside_the_papers_and_flags_the_regression(report):
    html, md = report
    text = md.read_text()
    # two seeds (0.4, 0.5) without per-chain outcomes: t on 1 df, 0.45 +- 12.706 x 0.1 / 2
    assert "| mdt | mdt | 2 seeds | 0.450 [-0.19, 1.09] |" in text
    assert "avg_len=4.410" in text and "tab: MDTV ssl abalations (method=MDT, cla=True, mgf=True)" in text
    assert "| mdt | eval/avg_len | 0.450 [-0.19, 1.09] (n=2 seeds) | 1.025 |" in text and "REGRESSION" in text
    assert "![Training loss](training_curves.png)" in text and (md.parent / "nights.png").stat().st_size > 5000
    page = html.read_text()
    assert page.count("data:image/png;base64,") == 2 and '<tr class="bad">' in page


@pytest.mark.slow
def test_report_opens_in_headless_chromium(report, tmp_path):
    exe = chromium()
    if exe is None:
        pytest.skip("no chromium in PATH (Debian: apt-get install chromium)")
    html, _ = report
    flags = [exe, "--headless=new", "--no-sandbox", "--disable-gpu", "--hide-scrollbars"]
    dom = subprocess.run(flags + ["--dump-dom", html.as_uri()], capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-2000:]
    assert "Regressions against earlier nights" in dom.stdout and "REGRESSION" in dom.stdout
    shot = tmp_path / "report.png"
    out = subprocess.run(flags + [f"--screenshot={shot}", "--window-size=1250,1600", html.as_uri()],
                         capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert out.returncode == 0 and shot.stat().st_size > 20000, out.stderr[-2000:]
