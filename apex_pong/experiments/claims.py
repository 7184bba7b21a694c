"""The paper's claims against the measured summaries: ``DIR/claims.md``.

Each claim compares two algorithms' means over seeds with their 95% intervals (Student-t, see
:mod:`apex_pong.experiments.stats`) from
``DIR/figN/summary.csv``. A claim is *reproduced* when the intervals are apart in the paper's
direction, *not reproduced* when they are apart the other way, *not resolved* when they overlap
or when a level was reached by only some seeds, and *not run* when its experiment, or one of the
algorithms it compares, has no runs in ``DIR``. For "episodes to +10" a seed that never got
there counts as slower than every seed that did: all seeds of one algorithm reaching it while
none of the other's did decides the claim. Each row names the measure its verdict uses
(``measure``): the training average plays with exploration (a distributed run's actors up to
epsilon 0.4), the greedy evaluation without.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

from apex_pong.experiments.paper import ALGORITHMS, EXPERIMENTS, algorithm_key

REPRODUCED, NOT_REPRODUCED, NOT_RESOLVED = "reproduced", "not reproduced", "not resolved"
#: What each summary metric a claim is judged by measures (the ``measure`` column).
MEASURES = {
    "episodes_to_target": "training games to a 10-game average of +10 (with exploration)",
    "final_avg_reward": "final training average (with exploration)",
    "episodes_to_90pct": "fine-tuning games to 90% of the pre-shift greedy score",
    "forgetting": "greedy baseline score before minus after fine-tuning",
}
NOT_RUN = "not run"


def _read(path: Path) -> dict[str, dict[str, str]]:
    if not path.is_file():
        return {}
    with open(path, newline="") as fh:
        return {algorithm_key(row["algorithm"]): row for row in csv.DictReader(fh)}


def _stat(row: dict[str, str] | None, key: str) -> dict[str, Any] | None:
    if row is None or f"{key}_mean" not in row:
        return None
    n, of = (int(x) for x in row[f"{key}_n"].split("/"))
    return {
        "mean": float(row[f"{key}_mean"]),
        "lo": float(row[f"{key}_ci_low"]),
        "hi": float(row[f"{key}_ci_high"]),
        "n": n,
        "of": of,
    }


def _fmt(s: dict[str, Any] | None, digits: int = 1) -> str:
    if s is None:
        return "not run"
    if s["n"] == 0:
        return f"never (0/{s['of']} seeds)"
    text = f"{s['mean']:.{digits}f}"
    if not math.isnan(s["lo"]):
        text += f" [{s['lo']:.{digits}f}, {s['hi']:.{digits}f}]"
    if s["n"] < s["of"]:
        text += f" ({s['n']}/{s['of']} seeds)"
    return text


def compare(a: dict[str, Any] | None, b: dict[str, Any] | None, better: str) -> str:
    """Is ``a`` better than ``b`` (``better``: "higher" or "lower")? A verdict word."""
    if a is None or b is None or a["of"] == 0 or b["of"] == 0:
        return NOT_RUN
    if better == "lower":  # reach metrics: a seed that never reached is the slowest
        if a["n"] == a["of"] and b["n"] == 0:
            return REPRODUCED
        if b["n"] == b["of"] and a["n"] == 0:
            return NOT_REPRODUCED

        # One side reached it with every seed, the other with some, and those were slower than
        # the first side's whole interval: the rest, slower still, cannot change that.
        def slowest(x):  # the lowest bound of the seeds that got there
            return x["mean"] if math.isnan(x["lo"]) else x["lo"]

        if b["n"] == b["of"] and 0 < a["n"] < a["of"] and slowest(a) > b["hi"]:
            return NOT_REPRODUCED
        if a["n"] == a["of"] and 0 < b["n"] < b["of"] and slowest(b) > a["hi"]:
            return REPRODUCED
    if (
        a["n"] < a["of"]
        or b["n"] < b["of"]
        or any(math.isnan(v) for v in (a["lo"], a["hi"], b["lo"], b["hi"]))
    ):
        return NOT_RESOLVED
    a_better = a["hi"] < b["lo"] if better == "lower" else a["lo"] > b["hi"]
    b_better = b["hi"] < a["lo"] if better == "lower" else b["lo"] > a["hi"]
    if a_better:
        return REPRODUCED
    if b_better:
        return NOT_REPRODUCED
    return NOT_RESOLVED + " (CIs overlap)"


def _label(key: str) -> str:
    return ALGORITHMS[key].label


def claim_rows(out: str | Path) -> list[dict[str, str]]:
    out = Path(out)
    fig4, fig5, fig6, fig7 = (_read(out / f / "summary.csv") for f in ("fig4", "fig5", "fig6", "fig7"))
    rows: list[dict[str, str]] = []

    def pair(claim, paper, table, a, b, key, better, digits=1):
        sa, sb = _stat(table.get(a), key), _stat(table.get(b), key)
        rows.append(
            {
                "claim": claim,
                "measure": MEASURES[key],
                "paper": paper,
                "measured": f"{_label(a)} {_fmt(sa, digits)} vs {_label(b)} {_fmt(sb, digits)}",
                "verdict": compare(sa, sb, better),
            }
        )

    pair(
        "fig4: noisy-net converges faster than DQN",
        "converges in about 300 episodes",
        fig4,
        "noisy",
        "dqn",
        "episodes_to_target",
        "lower",
        0,
    )
    pair(
        "fig4: noisy-net reaches a higher final reward than DQN",
        "significantly outperforms DQN",
        fig4,
        "noisy",
        "dqn",
        "final_avg_reward",
        "higher",
    )
    pair(
        "fig4: distributed DQN reaches a higher final reward than DQN",
        "distributed > sequential",
        fig4,
        "dqn-apex",
        "dqn",
        "final_avg_reward",
        "higher",
    )
    pair(
        "fig4: distributed noisy reaches a higher final reward than noisy",
        "distributed > sequential",
        fig4,
        "noisy-apex",
        "noisy",
        "final_avg_reward",
        "higher",
    )
    # fig5: the distributed noisy-net does best of all four.
    others = [k for k in ("dqn", "noisy", "dqn-apex") if k in fig5]
    best = _stat(fig5.get("noisy-apex"), "final_avg_reward")
    verdicts = [compare(best, _stat(fig5[k], "final_avg_reward"), "higher") for k in others]
    if not others or best is None:
        verdict = NOT_RUN
    elif all(v == REPRODUCED for v in verdicts):
        verdict = REPRODUCED
    elif any(v == NOT_REPRODUCED for v in verdicts):
        verdict = NOT_REPRODUCED
    else:
        verdict = NOT_RESOLVED + " (CIs overlap)"
    rows.append(
        {
            "claim": "fig5 (half speed): the distributed noisy-net does best",
            "measure": MEASURES["final_avg_reward"],
            "paper": "only distributed noisy shows a breakout",
            "measured": ", ".join(
                f"{_label(k)} {_fmt(_stat(fig5.get(k), 'final_avg_reward'))}" for k in ("noisy-apex", *others)
            )
            if fig5
            else "not run",
            "verdict": verdict,
        }
    )
    pair(
        "fig6 (changing medium): noisy-net beats DQN",
        "noisy-net vastly outperformed DQN",
        fig6,
        "noisy",
        "dqn",
        "final_avg_reward",
        "higher",
    )
    pair(
        "fig6 (changing medium): distributed noisy beats distributed DQN",
        "(shared medium: not in the paper)",
        fig6,
        "noisy-apex",
        "dqn-apex",
        "final_avg_reward",
        "higher",
    )
    # fig7: fine-tuning converges in 15 to 30 episodes (to 90% of the pre-shift score here).
    if fig7:
        parts, ok, bad = [], True, False
        for key, row in fig7.items():
            s = _stat(row, "episodes_to_90pct")
            parts.append(f"{_label(key)} {_fmt(s, 0)}")
            if s is None or s["n"] < s["of"] or math.isnan(s["hi"]):
                ok = False
                bad = bad or (s is not None and s["n"] == 0)
            elif s["hi"] > 30:
                ok = False
                bad = bad or s["lo"] > 30
        verdict = REPRODUCED if ok else (NOT_REPRODUCED if bad else NOT_RESOLVED)
        measured = "; ".join(parts)
        forgetting = "; ".join(f"{_label(k)} {_fmt(_stat(r, 'forgetting'))}" for k, r in fig7.items())
    else:
        verdict, measured, forgetting = NOT_RUN, "not run", "not run"
    rows.append(
        {
            "claim": "fig7: fine-tuning converges in 15 to 30 episodes",
            "measure": MEASURES["episodes_to_90pct"],
            "paper": "about 15 to 30 episodes",
            "measured": f"episodes to 90% of the pre-shift score: {measured}",
            "verdict": verdict,
        }
    )
    rows.append(
        {
            "claim": "fig7: forgetting of the baseline after fine-tuning",
            "measure": MEASURES["forgetting"],
            "paper": "asked in the abstract, not measured",
            "measured": f"greedy baseline score lost (before - after): {forgetting}",
            "verdict": "measured" if fig7 else NOT_RUN,
        }
    )
    return rows


def claims_markdown(out: str | Path) -> str:
    lines = [
        "| claim | paper | measure | measured: mean [95% Student-t CI] over seeds | verdict |",
        "|---|---|---|---|---|",
    ]
    for r in claim_rows(out):
        lines.append(f"| {r['claim']} | {r['paper']} | {r['measure']} | {r['measured']} | {r['verdict']} |")
    return "\n".join(lines) + "\n"


def write_claims(out: str | Path, force: bool = False) -> str:
    """Write ``out/claims.md`` (:func:`claims_markdown`) and return its text. ValueError, before
    anything is written, when ``out`` holds no experiment's summary.csv, or holds a claims.md
    and ``force`` is false."""
    from apex_pong.run.outputs import check_writable_output
    from apex_pong.run.rundir import atomic_write_text

    if not any((Path(out) / name / "summary.csv").is_file() for name in EXPERIMENTS):
        raise ValueError(f"{str(out)!r} holds no experiment's summary.csv")
    path = Path(out) / "claims.md"
    check_writable_output(path, force, "--out")
    text = claims_markdown(out)
    atomic_write_text(path, text)
    return text
