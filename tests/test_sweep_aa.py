"""The A/A check (platform/sweep/aa.py): one setting's seeds, split in two groups, compared by
the one verdict rule; a real difference between the groups is found, none is invented."""

from __future__ import annotations

import json

import numpy as np

from platform.sweep import aa


def _rows(seed_means: dict[int, float], chains: int = 50) -> list[dict]:
    """One setting's finished runs: chain lengths 0..5 around each seed's mean, fixed draws."""
    rng = np.random.default_rng(0)
    rows = []
    for seed, mean in seed_means.items():
        values = np.clip(np.round(rng.normal(mean, 1.2, chains)), 0, 5)
        values += mean - values.mean()  # the seed's mean exactly: the test sets the spread
        rows.append({"key": f"k{seed}", "params": {"model.mgf.mask_ratio": 0.75}, "seed": seed,
                     "units": {"eval/avg_len": values.tolist()}})
    return rows


def test_the_seed_groups_interleave():
    assert aa.seed_groups([3, 0, 2, 1, 4]) == ([0, 2, 4], [1, 3])


def test_groups_of_one_setting_read_no_difference_and_a_shifted_group_is_found():
    same = aa.aa_tables(_rows({0: 1.2, 1: 1.5, 2: 1.5, 3: 1.2}), "eval/avg_len", "max", ["eval/avg_len"])
    assert len(same) == 1 and same[0]["groups"] == ([0, 2], [1, 3])
    (row,) = [r for r in same[0]["table"]["settings"] if not r["reference"]]
    assert row["comparison"]["seeds_a"] == 2 and row["comparison"]["verdict"] == "no detectable difference"
    assert len(same[0]["pairs"]) == 6  # every pair of single seeds, chain-level only
    # the rule is not blind: seeds 1 and 3 far above 0 and 2 (tight groups) is a difference
    shifted = aa.aa_tables(_rows({0: 1.0, 1: 3.0, 2: 1.1, 3: 3.1}), "eval/avg_len", "max", ["eval/avg_len"])
    (row,) = [r for r in shifted[0]["table"]["settings"] if not r["reference"]]
    assert row["comparison"]["verdict"] == "better"
    assert "seeds [0, 2] against seeds [1, 3]" in aa.format_aa(shifted[0], ["eval/avg_len"])


def test_the_command_reads_a_sweeps_results_and_refuses_too_few_seeds(tmp_path, capsys):
    table = {"primary": "eval/avg_len", "mode": "max"}
    (tmp_path / "results.json").write_text(json.dumps({"rows": _rows({0: 1.2, 1: 1.5, 2: 1.4, 3: 1.3}),
                                                       "table": table}))
    assert aa.main([str(tmp_path)]) == 0
    assert "(A/A)" in capsys.readouterr().out
    (tmp_path / "results.json").write_text(json.dumps({"rows": _rows({0: 1.2, 1: 1.5}), "table": table}))
    assert aa.main([str(tmp_path)]) == 2
    assert "no setting has 4 or more seeds" in capsys.readouterr().err
