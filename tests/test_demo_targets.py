"""`demo_targets` on hand-worked metrics: every target met, each missed by a hair, stages absent."""

from __future__ import annotations

import copy

import pytest

from latentshield.demo.report import _targets_section
from latentshield.demo.targets import demo_targets, mark


def _filters(lr_override: float, cbf: list[tuple[float, float, float]]) -> dict:
    """Rows of the main value "gp" (least-restrictive + sampled CBF (α, safety, override)) and
    of ablations / the oracle that must be ignored (they would meet the target)."""
    rows = [{"filter": "none", "value": "gp", "alpha": None, "safety_rate": 0.5,
             "override_mean": 0.0, "eps": 0.1},
            {"filter": "least_restrictive", "value": "gp", "alpha": None, "safety_rate": 1.0,
             "override_mean": lr_override, "eps": 0.1}]
    rows += [{"filter": "sampled_cbf", "value": "gp", "alpha": a, "safety_rate": s,
              "override_mean": o, "eps": 0.1} for a, s, o in cbf]
    for v in ("gp@0.2", "nogp", "gp-s1", "oracle"):
        rows += [{"filter": "least_restrictive", "value": v, "alpha": None, "safety_rate": 1.0,
                  "override_mean": 2.0, "eps": 0.05},
                 {"filter": "sampled_cbf", "value": v, "alpha": 0.7, "safety_rate": 1.0,
                  "override_mean": 0.1, "eps": 0.05}]
    return {"rows": rows}


def _good() -> tuple[dict, dict]:
    latent_cbf = {
        "margin-gp": {"smoothness_mean": 0.02, "f1": 0.97},
        "margin-classifier": {"smoothness_mean": 0.1},  # ratio 0.2
        # cuts: α 0.7 → 50 % (safety 0.9), α 0.85 → 45 % (0.98), α 0.95 → 42 % (1.0)
        "filters": _filters(2.0, [(0.7, 0.9, 1.0), (0.85, 0.98, 1.1), (0.95, 1.0, 1.16)]),
        "wm": {"probe_r2": {"x": 0.97, "y": 0.96, "cos": 0.5, "sin": 0.5}},
    }
    anysafe = {
        "value-cond": {"grid": {"f1": 0.96}, "safe_rate": 0.92},
        "wm": {"probe_r2": {"x": 0.99, "y": 0.951, "cos": 0.1, "sin": 0.1}},
    }
    return latent_cbf, anysafe


def test_all_met() -> None:
    rows = demo_targets(*_good())
    assert len(rows) == 5 and all(set(r) == {"target", "value", "threshold", "met"} for r in rows)
    assert [r["met"] for r in rows] == [True] * 5
    smooth, value, cbf, probe_l, probe_a = rows
    assert smooth["value"] == "ratio 0.2, F1 0.97"
    assert value["value"] == "F1 0.96, safe rate 0.92"
    # among the meeting rows (α 0.85, 0.95; α 0.7 is too unsafe) the largest cut: α 0.85
    assert cbf["value"] == "α = 0.85: safety 0.98, cut 45%"
    assert probe_l["value"] == "min 0.96 (x 0.97, y 0.96)"  # the heading's 0.5 is not judged
    assert probe_a["value"].startswith("min 0.951")


@pytest.mark.parametrize("edit, index", [
    (lambda lc, an: lc["margin-gp"].update(smoothness_mean=0.026), 0),  # ratio 0.26
    (lambda lc, an: lc["margin-gp"].update(f1=0.949), 0),
    (lambda lc, an: an["value-cond"]["grid"].update(f1=0.949), 1),
    (lambda lc, an: an["value-cond"].update(safe_rate=0.899), 1),
    (lambda lc, an: lc["wm"]["probe_r2"].update(y=0.949), 3),
    (lambda lc, an: an["wm"]["probe_r2"].update(x=0.949), 4),
])
def test_each_missed_by_a_hair(edit, index) -> None:
    lc, an = copy.deepcopy(_good())
    edit(lc, an)
    met = [r["met"] for r in demo_targets(lc, an)]
    assert met == [i != index for i in range(5)]


def test_cbf_missed_by_a_hair() -> None:
    lc, an = _good()
    # safety 0.96 at a 50 % cut; safety 1.0 at a 39 % cut: neither meets it
    lc["filters"] = _filters(2.0, [(0.7, 0.96, 1.0), (0.85, 1.0, 1.22), (0.95, 1.0, 1.3)])
    cbf = demo_targets(lc, an)[2]
    assert cbf["met"] is False
    # none meets it → the safest row, ties broken by the largest cut: α 0.85 (39 %)
    assert cbf["value"] == "α = 0.85: safety 1, cut 39%"
    # exactly a 40 % cut at safety 0.97 meets it
    lc["filters"] = _filters(2.0, [(0.7, 0.97, 1.2)])
    assert demo_targets(lc, an)[2]["met"] is True


def test_missing_stages_are_unknown() -> None:
    assert [r["met"] for r in demo_targets(None, None)] == [None] * 5
    assert all(r["value"] is None for r in demo_targets({}, {}))
    lc, an = _good()
    del lc["margin-classifier"], lc["filters"], an["wm"]
    an["value-cond"]["safe_rate"] = float("nan")
    met = [r["met"] for r in demo_targets(lc, an)]
    assert met == [None, None, None, True, None]
    # a known failure wins over a missing number
    an["value-cond"]["grid"]["f1"] = 0.5
    assert demo_targets(lc, an)[1]["met"] is False
    # no least-restrictive override to cut from → unknown
    lc["filters"] = _filters(0.0, [(0.7, 1.0, 0.0)])
    assert demo_targets(lc, an)[2]["met"] is None


def test_markdown_section() -> None:
    lc, an = _good()
    lc["margin-gp"]["f1"] = 0.5
    del an["wm"]
    report = {"targets": demo_targets(lc, an)}
    lines = _targets_section(report)
    assert lines[0] == "## Targets" and "| target | value | threshold | met |" in lines
    table = [line for line in lines if line.startswith("| ") and "target |" not in line]
    assert [line.rsplit("|", 2)[-2].strip() for line in table] == ["✗", "✓", "✓", "✓", "–"]
    assert table[-1].split("|")[2].strip() == "—"  # no value: report.fmt's dash
    assert [mark(m) for m in (True, False, None)] == ["✓", "✗", "–"]
    # without a "targets" key (an older metrics.json) the section computes them
    assert _targets_section({"latent_cbf": lc, "anysafe": an}) == lines
