"""The compare stage against earlier nights in MLflow: a planted regression is flagged, noise is not."""

import pytest

from platform.config import ConfigError
from platform.pipeline.compare import compare_stages, judge, load_paper_tables, paper_row
from platform.tracking import Tracker


def _night(tracker, values, stage="mdt", pipeline="nightly", digest="abc", reused=False):
    """Log one pipeline run with one seed run per value, the way the runner tags them."""
    night = tracker.start_run(f"pipeline-{pipeline}", tags={"kind": "pipeline", "pipeline": pipeline})
    stage_run = tracker.start_run(stage, parent_run_id=night, tags={"kind": "pipeline_stage"})
    for seed, value in enumerate(values):
        tags = {"kind": "pipeline_seed", "pipeline": pipeline, "stage": stage, "seed": str(seed),
                "pipeline_run_id": night, "config_digest": digest, "policy": "mdt"}
        if reused:
            tags["reused"] = "true"
        run = tracker.start_run(f"{stage}-seed{seed}", parent_run_id=stage_run, tags=tags)
        tracker.log_metrics(run, {"eval/avg_len": value, "eval/sr_1": min(1.0, value / 2)})
        tracker.end_run(run)
    tracker.end_run(stage_run)
    tracker.end_run(night)
    return night


PARAMS = {"metrics": {"eval/avg_len": "max"}, "k": 2.0, "min_band": 0.1, "history": 7}


@pytest.fixture
def tracker(mlflow_uri):
    tr = Tracker(mlflow_uri, "nightly-test")
    for values in ([1.00, 1.10, 0.90], [1.05, 0.95, 1.00], [0.95, 1.05, 1.10]):
        _night(tr, values)
    return tr


def _verdict(tracker, night):
    (row,) = compare_stages(tracker, "nightly", night, ["mdt"], None, PARAMS, {"eval/avg_len": "max"})["rows"]
    return row


def test_a_planted_worse_night_is_flagged_as_regression(tracker):
    row = _verdict(tracker, _night(tracker, [0.55, 0.60, 0.50]))
    assert row["regression"] and row["status"] == "REGRESSION"
    assert row["nights"] == 3 and row["reference"] == pytest.approx(1.0111, abs=1e-3)
    assert row["band"] == pytest.approx(2 * row["sigma"]) and row["band"] < row["drop"]


def test_a_night_inside_the_noise_band_is_not_flagged(tracker):
    row = _verdict(tracker, _night(tracker, [0.90, 1.00, 0.85]))  # 0.10 below, band ~0.16
    assert not row["regression"] and row["status"] == "ok"
    assert 0 < row["drop"] < row["band"]


def test_an_improvement_is_never_a_regression(tracker):
    assert not _verdict(tracker, _night(tracker, [2.0, 2.1, 1.9]))["regression"]


def test_history_ignores_other_configs_and_reused_nights(tracker):
    _night(tracker, [3.0, 3.0, 3.0], digest="other")  # another config: another series
    _night(tracker, [3.0, 3.0, 3.0], reused=True)  # a skipped night repeating an old result
    row = _verdict(tracker, _night(tracker, [1.0, 1.0, 1.0]))
    assert row["nights"] == 3 and not row["regression"]


def test_without_history_there_is_no_verdict(mlflow_uri):
    tr = Tracker(mlflow_uri, "fresh")
    row = _verdict(tr, _night(tr, [0.1]))
    assert row["status"] == "no history" and not row["regression"]


def test_min_band_protects_single_seed_nights():
    assert not judge([0.95], [[1.0], [1.0]], "max", k=2.0, min_band=0.1)["regression"]
    assert judge([0.85], [[1.0], [1.0]], "max", k=2.0, min_band=0.1)["regression"]
    assert judge([1.2], [[1.0], [1.0]], "min", k=2.0, min_band=0.1)["regression"]


def test_paper_tables_hold_the_papers_numbers_under_their_labels():
    tables = load_paper_tables()
    assert set(tables) >= {"tab: CALVIN Long horizon", "tab: libero ablations", "tab: MDTV ssl abalations",
                           "tab: masking rate MGF", "tab: prediction horizon MGF", "tab: MT-ACT Ablations"}
    mdt = paper_row({"table": "tab: CALVIN Long horizon", "where": {"train": "ABCD", "method": "MDT"}})
    assert mdt["avg_len"] == 4.41 and mdt["sr_1"] == 0.978
    # A transcription check: the average length is the sum of the five success rates (CALVIN's
    # metric). Three rows of the .tex itself break it by 0.04-0.13; they are kept as printed.
    printed_inconsistent = {("ABCD", "Distill-D"), ("MDT-V Abl. 1", False), ("MDT-V", True, False)}
    for label in ("tab: CALVIN Long horizon", "tab: MDTV ssl abalations"):
        for row in tables[label]["rows"]:
            key = tuple(row[k] for k in tables[label]["keys"])
            if key in printed_inconsistent or key[:2] in printed_inconsistent:
                continue
            total = sum(row[f"sr_{i}"] for i in range(1, 6))
            assert total == pytest.approx(row["avg_len"], abs=0.015), row
    lib = paper_row({"table": "tab: libero ablations", "where": {"method": "MDT", "cla": True, "mgf": True}})
    assert lib["spatial"] == 78.5 and lib["average"] == 74.3
    with pytest.raises(ConfigError, match="matches 2 rows"):
        paper_row({"table": "tab: MDTV ssl abalations", "where": {"method": "MDT"}})
