"""The reproduction scorecard: each directional claim of the paper, tested on our runs.

For every claim a pipeline lists (`{claim, treatment: <stage>, control: <stage>}`), the two
stages' per-chain outcomes (all seeds) are compared with platform/stats.py: the difference
"treatment minus control" of the claim's metric, Welch's t on the seed means with its 95 %
interval, and the one verdict rule (`stats.verdicts`, Holm over the card) in the claim's
direction: "reproduced" when it reads better on the paper's side, "contradicted" when on the
other, "not detected" otherwise (with the difference this design would detect with 80 %
power); with one seed in an arm, no verdict about settings. The claims and the paper's
numbers are data (platform/paper_claims.yaml, platform/paper_results.yaml); nothing here is
tuned to a verdict.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from platform import stats
from platform.config import ConfigError, suggest
from platform.pipeline.compare import load_paper_tables, paper_column, paper_row, read_entries

CLAIMS_FILE = Path(__file__).resolve().parent.parent / "paper_claims.yaml"
DIRECTIONS = ("higher", "lower")
CARD_WORDS = {"better": "reproduced", "worse": "contradicted", stats.NO_DIFFERENCE: "not detected"}


def load_claims(path: Path = CLAIMS_FILE) -> dict[str, dict]:
    """The claims file: id -> {claim, metric, direction, paper: {treatment, control}}."""
    claims = read_entries(path, "claims", "claim", ("claim", "metric", "direction", "paper"))
    for name, c in claims.items():
        if c["direction"] not in DIRECTIONS:
            raise ConfigError(f"{path}: claim {name!r}: direction must be one of {DIRECTIONS}, "
                              f"got {c['direction']!r}")
        if not {"treatment", "control"} <= set(c["paper"]):
            raise ConfigError(f"{path}: claim {name!r}: paper needs 'treatment' and 'control' rows")
    return claims


def paper_difference(claim: dict, tables: dict) -> float | None:
    """The paper's treatment-minus-control value of the claim's metric (None if not printed)."""
    col = paper_column(claim["metric"])
    t, c = paper_row(claim["paper"]["treatment"], tables), paper_row(claim["paper"]["control"], tables)
    return t[col] - c[col] if col in t and col in c else None


def score(entries: list[dict], units: dict[str, list[dict]], claims: dict | None = None,
          tables: dict | None = None) -> dict:
    """The card: one row per entry {claim, treatment, control}; `units` maps a stage to its
    per-seed unit dicts (platform.benchmarks.units)."""
    claims = claims if claims is not None else load_claims()
    tables = tables if tables is not None else load_paper_tables()
    rows = []
    for entry in entries:
        name = entry["claim"]
        if name not in claims:
            raise ConfigError(f"scorecard: unknown claim {name!r}{suggest(name, claims)}")
        claim = claims[name]
        metric = claim["metric"]
        arms = {}
        for arm in ("treatment", "control"):
            stage = entry[arm]
            if stage not in units:
                raise ConfigError(f"scorecard: claim {name!r}: stage {stage!r} has no results")
            arms[arm] = [u.get(metric, []) for u in units[stage]]
        rows.append({
            "claim": name, "text": claim["claim"], "metric": metric, "direction": claim["direction"],
            "treatment": entry["treatment"], "control": entry["control"],
            "treatment_estimate": stats.estimate(arms["treatment"], rate=metric != "eval/avg_len").as_dict(),
            "control_estimate": stats.estimate(arms["control"], rate=metric != "eval/avg_len").as_dict(),
            "comparison": stats.compare(arms["treatment"], arms["control"]),
            "paper_difference": paper_difference(claim, tables),
        })
    # the claim's direction is the mode: "better" in it reproduces the paper
    judged = stats.verdicts({i: r["comparison"] for i, r in enumerate(rows)},
                            {i: "max" if r["direction"] == "higher" else "min" for i, r in enumerate(rows)})
    for i, row in enumerate(rows):
        c = judged[i]
        row.update(comparison=c.as_dict(), p_holm=c.p_holm, detectable=c.detectable,
                   verdict=CARD_WORDS.get(c.verdict, c.verdict))
    return {"rows": rows}


def format_card(card: dict) -> str:
    """The card as a markdown table with how to read it."""
    head = ["claim (paper)", "treatment vs control", "paper Δ", "ours Δ [95 % CI]", "n", "p (Holm)",
            "verdict"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in card["rows"]:
        c = stats.Comparison(**{**r["comparison"], "p_holm": r["p_holm"]})
        paper = "-" if r["paper_difference"] is None else f"{r['paper_difference']:+.2f}"
        verdict = r["verdict"]
        if verdict == "not detected" and r["detectable"] == r["detectable"]:  # not nan
            verdict += f" (detectable: {r['detectable']:.2f})"
        n = f"{r['treatment_estimate']['units']} / {r['control_estimate']['units']}"
        lines.append("| " + " | ".join([
            f"{r['text']} ({r['metric'].replace('eval/', '')} {r['direction']})",
            f"{r['treatment']} vs {r['control']}", paper, stats.fmt_diff(c, 2), n,
            stats.fmt_p(c.p_holm), verdict]) + " |")
    return "\n".join(lines) + "\n\n" + (
        "Ours Δ: treatment minus control of the seed means, 95 % interval of Welch's t on the "
        "seed means (its df in brackets; the training seed is the unit of replication, so "
        "between-seed and chain-level noise are both in it). p: the same test, Holm-adjusted over "
        "the card. Verdict at Holm p < 0.05: reproduced (on the paper's side), contradicted (on "
        "the other), not detected (the detectable difference is the one found with 80 % power "
        "at Holm's strictest threshold); with one seed in an arm, the two trained policies are "
        "compared, not the settings, and no verdict is given. n: chains (seeds x chains) per "
        "arm. The paper's numbers are CALVIN ABCD->D at full scale; ours are the play table at "
        "smoke scale, so only directions are compared.")


def card_markdown(card: dict, title: str, when: str, code: str) -> str:
    """A standalone scorecard page (what `scorecard.md` holds)."""
    return f"# {title}\n\nRun {when}, commit `{code}`.\n\n{format_card(card)}\n"


def claims_of(params: dict[str, Any]) -> list[dict]:
    """A scorecard stage's `claims:` entries, checked for their keys."""
    entries = params.get("claims") or []
    if not isinstance(entries, list) or not entries:
        raise ConfigError("a scorecard stage needs 'claims': a list of {claim, treatment, control}")
    for e in entries:
        if not isinstance(e, dict) or not {"claim", "treatment", "control"} <= set(e):
            raise ConfigError(f"scorecard entry {e!r}: needs 'claim', 'treatment' and 'control'")
    return entries
