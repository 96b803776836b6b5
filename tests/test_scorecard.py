"""The reproduction scorecard: the paper's claims as data, verdicts read off our intervals."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from platform.config import ConfigError
from platform.pipeline.scorecard import format_card, load_claims, paper_difference, score
from platform.pipeline.spec import load_pipeline


def _chains(mean: float, seeds: int = 3, n: int = 100, seed: int = 0) -> list[dict]:
    """Per-seed unit dicts of chain lengths around `mean` (0..5)."""
    rng = np.random.default_rng(seed)
    return [{"eval/avg_len": np.clip(rng.poisson(mean, n), 0, 5).astype(float).tolist()} for _ in range(seeds)]


def test_every_claim_names_paper_rows_that_exist():
    from platform.pipeline.compare import load_paper_tables

    claims, tables = load_claims(), load_paper_tables()
    assert {"aux_losses", "mgf_alone", "cla_alone", "adaln_vs_noise_token",
            "encoder_decoder_vs_encoder_free", "mdt_vs_mt_act"} <= set(claims)
    for claim in claims.values():
        assert paper_difference(claim, tables) is not None
    assert paper_difference(claims["aux_losses"], tables) == pytest.approx(4.31 - 3.34)
    assert paper_difference(claims["encoder_decoder_vs_encoder_free"], tables) == pytest.approx(4.18 - 1.41)


def test_verdicts_follow_the_seed_level_test_and_the_papers_direction():
    units = {"full": _chains(2.0, seed=1), "none": _chains(1.0, seed=2), "same": _chains(1.0, seed=3),
             "worse": _chains(0.4, seed=4)}
    entries = [{"claim": "aux_losses", "treatment": "full", "control": "none"},
               {"claim": "mgf_alone", "treatment": "same", "control": "none"},
               {"claim": "cla_alone", "treatment": "worse", "control": "none"}]
    rows = {r["claim"]: r for r in score(entries, units)["rows"]}
    full = rows["aux_losses"]
    assert full["verdict"] == "reproduced" and full["comparison"]["lo"] > 0
    same = rows["mgf_alone"]
    assert same["verdict"] == "not detected" and same["comparison"]["lo"] <= 0 <= same["comparison"]["hi"]
    assert 0 < same["detectable"] < 1.0
    worse = rows["cla_alone"]
    assert worse["verdict"] == "contradicted" and worse["comparison"]["hi"] < 0
    assert all(r["p_holm"] >= r["comparison"]["p"] for r in rows.values())
    text = format_card({"rows": list(rows.values())})
    assert "reproduced" in text and "contradicted" in text and "not detected (detectable: " in text
    assert "300 / 300" in text  # n: seeds x chains per arm
    assert all(r["comparison"]["df"] == 4 for r in rows.values())  # 3 seeds per arm: t on 4 df


def test_a_claim_with_one_seed_per_arm_gets_no_verdict_about_settings():
    units = {"full": _chains(3.0, seeds=1, seed=1), "none": _chains(0.5, seeds=1, seed=2)}
    (row,) = score([{"claim": "aux_losses", "treatment": "full", "control": "none"}], units)["rows"]
    assert row["comparison"]["lo"] > 1.0  # the two trained policies clearly differ
    assert row["verdict"] == "1 seed: compares these two trained policies, not the settings"


def test_unknown_claims_and_arms_are_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="did you mean 'aux_losses'"):
        score([{"claim": "aux_loss", "treatment": "a", "control": "b"}], {"a": [], "b": []})
    spec = yaml.safe_load(open("pipelines/reproduce_smoke.yaml"))
    spec["stages"][-2]["claims"][0]["control"] = "nowhere"
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(spec))
    with pytest.raises(ConfigError, match="control 'nowhere' is not one of its inputs"):
        load_pipeline(bad)


def test_the_shipped_scorecard_pipeline_covers_every_claim_with_three_seeds_and_100_chains():
    spec = load_pipeline("pipelines/reproduce_smoke.yaml")
    card = spec.stage("scorecard")
    assert {e["claim"] for e in card.params["claims"]} == set(load_claims())
    assert spec.seeds == (0, 1, 2) and spec.overrides["eval.num_chains"] >= 100
