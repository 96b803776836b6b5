"""The benchmark scripts run end to end on tiny inputs and report what they claim to measure."""

from __future__ import annotations

from benchmarks.trial_profile import (
    BWD_ENGINE,
    EVAL_PARTS,
    OPTIM,
    SIM_PARTS,
    TRAIN_PARTS,
    UNATTRIBUTED,
    main,
)


def test_the_trial_profile_times_every_part_and_its_rows_add_up_to_the_whole_step(capsys) -> None:
    out = main(["--reps", "1", "--quick"])
    printed = capsys.readouterr().out
    eval_parts = EVAL_PARTS + (SIM_PARTS if out["sim"] else ())
    for rows, parts in ((out["train"], TRAIN_PARTS), (out["eval"], eval_parts)):
        by_part = {r["part"]: r for r in rows}
        assert list(by_part) == [*parts, UNATTRIBUTED]
        # every range fired: a part whose wrapper never ran would show 0 ms (the engine row is a
        # difference of two runs and may be either sign on a busy machine)
        assert [p for p in parts if p != BWD_ENGINE and by_part[p]["ms"] <= 0] == []
        assert abs(sum(r["share"] for r in rows) - 1.0) < 0.05
        # the ranges cover the step: only Python glue between them is left over
        assert abs(by_part[UNATTRIBUTED]["share"]) < 0.1
        for p in parts:
            assert f"| {p} |" in printed
    train = {r["part"]: r for r in out["train"]}
    # FLOPs land where the convolutions and matmuls run, and backward does about twice forward
    assert train["ResNet static"]["gflop"] > 0 and train["MGF decoder"]["gflop"] > 0
    assert 1.5 < train["backward: ResNet goal"]["gflop"] / train["ResNet goal"]["gflop"] < 2.5
    assert train[OPTIM]["gflop"] == 0
    assert out["peak_before"] > 0 and out["peak_after"] > 0
    assert "GEMM peak before" in printed and "load average after" in printed
