"""The demo's pusht experiment (issue 16): its config, the CLI's experiment list, the filter plan
without a ground truth, the targets by hand, the closed-loop table, and (slow) the tiny chain
end to end."""

from __future__ import annotations

import json

import click
import pytest
from click.testing import CliRunner

from latentshield.cli import main
from latentshield.commands.demo import _experiments
from latentshield.demo import DEFAULT_EXPERIMENTS, EXPERIMENTS, DemoConfig
from latentshield.demo.experiments import STAGES
from latentshield.demo.stages.filters import filter_plan
from latentshield.demo.targets import demo_targets
from latentshield.filters.table import closed_loop_table


def test_for_experiment_applies_the_pusht_overrides_only_to_pusht():
    cfg = DemoConfig.tiny(pusht={"max_steps": 50, "wm": {"steps": 3}})
    pusht = cfg.for_experiment("pusht")
    assert pusht.max_steps == 50 and pusht.wm == {"steps": 3} and pusht.pusht == {}
    assert pusht.episodes == cfg.episodes and pusht.seed == cfg.seed
    assert cfg.for_experiment("latent-cbf") is cfg and cfg.for_experiment("anysafe") is cfg
    assert DemoConfig.quick().for_experiment("pusht").max_steps == 300
    assert DemoConfig.quick().for_experiment("latent-cbf").max_steps == 100
    with pytest.raises(ValueError, match="unknown experiment 'nope'"):
        cfg.for_experiment("nope")
    with pytest.raises(ValueError, match=r"cannot set \['seed'\]"):
        DemoConfig.tiny(pusht={"seed": 2})
    with pytest.raises(ValueError, match="max_steps must be a positive integer"):
        DemoConfig.tiny(pusht={"max_steps": 0})
    record = json.loads(json.dumps(cfg.to_dict()))
    assert DemoConfig.from_dict(record) == cfg


def test_experiments_option():
    assert EXPERIMENTS["pusht"] == "pusht-keepout"
    assert _experiments("both") == _experiments("all") == DEFAULT_EXPERIMENTS
    assert DEFAULT_EXPERIMENTS == ("latent-cbf", "anysafe")  # pusht only when asked for
    assert _experiments("pusht") == ("pusht",)
    assert _experiments("pusht-anysafe, pusht") == ("pusht", "pusht-anysafe")
    assert _experiments("pusht, both") == ("latent-cbf", "anysafe", "pusht")  # the demo's order
    with pytest.raises(click.BadParameter, match="unknown experiment 'pushT'"):
        _experiments("pushT")
    result = CliRunner().invoke(main, ["demo", "--experiments", "dubins", "--out", "x"])
    assert result.exit_code == 2 and "unknown experiment 'dubins'" in result.output


def test_filter_plan_without_ground_truth_has_no_reference_eps_nor_seeds():
    cfg = DemoConfig.tiny()
    full = filter_plan(cfg)
    assert [g["tag"] for g in full] == ["gp", "gp@0.2", "nogp", "gp-s1"]
    plan = filter_plan(cfg, extra=False)
    assert [g["tag"] for g in plan] == ["gp", "nogp"]
    assert plan[0] == full[0] and plan[1] == full[2]


def _row(name, filt, value, safety, goal, sg, eps=0.1):
    return {"row": name, "filter": filt, "value": value, "safety_rate": safety,
            "goal_rate": goal, "safe_goal_rate": sg, "eps": eps}


def _pusht(cbf_sg: float = 0.5, cbf_safety: float = 0.96, lr_sg: float = 0.3) -> dict:
    rows = [_row("none", "none", "gp", 0.6, 0.6, 0.35, eps=None),
            _row("gp/lr", "least_restrictive", "gp", 1.0, 0.3, lr_sg),
            _row("gp/cbf_a0.7", "sampled_cbf", "gp", cbf_safety, 0.55, cbf_sg),
            _row("gp/cbf_a0.95", "sampled_cbf", "gp", 0.99, 0.2, 0.2),
            _row("nogp/lr", "least_restrictive", "nogp", 1.0, 0.1, 0.1),
            _row("nogp/cbf_a0.7", "sampled_cbf", "nogp", 0.9, 0.7, 0.6)]  # too unsafe
    return {"nominal": {"goal_rate": 0.62, "safe_rate": 0.65},
            "filters": {"rows": rows},
            "wm": {"probe_r2": {"agent_x": 0.99, "agent_y": 0.98, "block_x": 0.93,
                                "block_y": 0.91, "block_cos": 0.2, "block_sin": 0.1}}}


def test_pusht_targets_by_hand():
    assert len(demo_targets(None, None)) == 5  # no pusht section, no pusht rows
    nominal, cbf, probe = demo_targets(None, None, _pusht())[5:]
    assert nominal["met"] is True and nominal["value"] == "success 0.62, violation 0.35"
    # gp/cbf_a0.7: safety 0.96 ≥ 0.95, 0.5 ≥ 0.8 × 0.6 = 0.48 and 0.5 > gp/lr's 0.3
    assert cbf["met"] is True and cbf["value"].startswith("gp/cbf_a0.7: safety 0.96")
    assert probe["met"] is True and probe["value"].startswith("min 0.91")  # angle not judged
    assert demo_targets(None, None, _pusht(cbf_sg=0.47))[6]["met"] is False  # < 0.48
    assert demo_targets(None, None, _pusht(cbf_safety=0.94))[6]["met"] is False
    assert demo_targets(None, None, _pusht(lr_sg=0.5))[6]["met"] is False  # not above LR
    missed = _pusht()
    missed["nominal"]["safe_rate"] = 0.71  # violates in 29 %
    missed["wm"]["probe_r2"]["block_y"] = 0.899
    rows = demo_targets(None, None, missed)
    assert rows[5]["met"] is False and rows[7]["met"] is False
    del missed["wm"]["probe_r2"]["block_x"]
    assert demo_targets(None, None, missed)[7]["met"] is None
    assert [r["met"] for r in demo_targets(None, None, {})[5:]] == [None, None, None]


def _zones(kept=(0.97, 0.96, 0.95), zones=5) -> dict:
    rows = {f"{r:g}": {"filter": {"kept_rate": k, "clear_rate": k - 0.1, "kept_ci95": [0.9, 1],
                                  "goal_rate": 0.5}, "none": {"kept_rate": 0.6}}
            for r, k in zip((40.0, 60.0, 80.0), kept, strict=True)}
    cons = [{"name": f"c{j}", "centre": [100.0 + j, 200.0]} for j in range(zones)]
    per = {k: {k: [{"episodes": 20, "kept_rate": 1.0, "clear_rate": 0.9}] * zones,
               "none": [{"episodes": 20, "kept_rate": 0.5, "clear_rate": 0.4}] * zones}
           for k in rows}
    return {"env": "pusht-anysafe", "collect": {"episodes": 3, "steps": 9},
            "calibrate": {"alpha": 0.05, "rows": [{"radius": 40.0, "delta": -0.5,
                                                   "n_calibration_frames": 10, "recall": 0.96,
                                                   "fpr": 0.2}]},
            "closed-loop": {"radii": [40.0, 60.0, 80.0], "rows": rows, "constraints": cons,
                            "by_constraint": per, "episodes": 100, "deltas": {"40": -0.5},
                            "thresholds": {"40": 0.6}, "train_delta": -0.9, "margin": 0.1,
                            "fallback": "lookahead", "horizon": 16}}


def test_pusht_anysafe_target_and_section_by_hand():
    from latentshield.demo.report import _pusht_anysafe_section

    assert len(demo_targets(None, None, None, None)) == 5
    row = demo_targets(None, None, None, _zones())[5]
    assert row["met"] is True and row["value"].startswith("5 zones; kept 0.97 / 0.96 / 0.95 at "
                                                          "40 / 60 / 80 px (body clear 0.87")
    assert demo_targets(None, None, None, _zones(kept=(0.97, 0.94, 0.99)))[5]["met"] is False
    assert demo_targets(None, None, None, _zones(zones=4))[5]["met"] is False  # too few zones
    assert demo_targets(None, None, None, {})[5]["met"] is None
    never = _zones(kept=(1.0, 1.0, 1.0))
    never["closed-loop"]["vacuous"] = ["40", "80"]  # kept only by never letting the nominal act
    row = demo_targets(None, None, None, never)[5]
    assert row["met"] is False and row["value"].endswith("never keep the nominal at 40 / 80 px")
    assert "**At 40 / 80 px the threshold on V" in "\n".join(_pusht_anysafe_section(never))
    text = "\n".join(_pusht_anysafe_section(_zones()))
    assert "ε [px]" in text and "paper" not in text.split("### Constraint")[0]
    assert "| c4 | (104, 200) | 1 / 0.5 (20) | 1 / 0.5 (20) | 1 / 0.5 (20) |" in text
    assert "| 40 | -0.5 | 0.6 | 0.97 [0.9, 1] | 0.87 |" in text


def test_closed_loop_table_has_latency_and_the_oracle_column_only_with_oracle_rows():
    base = {"safe_goal_ci": [0.1, 0.9], "safety_rate": 1.0, "goal_rate": 0.5,
            "safe_goal_rate": 0.4, "override_mean": 30.0, "override_std": 5.0,
            "intervention_rate": 0.2, "min_margin_mean": 12.0, "min_margin_p5": 3.0,
            "latency_ms": 4.25}
    table = closed_loop_table([{"row": "gp/cbf_a0.7", "eps": 0.1, **base}])
    head, _, row = table.splitlines()
    assert head.endswith("| latency ms |") and "vs oracle" not in head
    assert row.endswith("| 12.000, 3.000 | 4.25 |")
    with_oracle = closed_loop_table([{"row": "cbf", "eps": 0.1, "oracle_ratio": 0.5, **base}])
    assert with_oracle.splitlines()[0].endswith("| latency ms | vs oracle |")
    assert with_oracle.splitlines()[2].endswith("| 4.25 | 0.50 |")


@pytest.mark.slow
def test_tiny_pusht_demo_end_to_end(tmp_path):
    pytest.importorskip("gym_pusht")
    out, work = tmp_path / "report", tmp_path / "work"
    args = ["demo", "--preset", "tiny", "--experiments", "pusht", "--out", str(out),
            "--work", str(work)]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert "latent_cbf" not in metrics and "anysafe" not in metrics
    pt = metrics["pusht"]
    assert pt["env"] == "pusht-keepout" and "gt" not in pt
    stages = [r["stage"] for r in metrics["stages"]]
    assert stages == ["collect", "demos", "policy", "rollouts", "merge", "wm", "nominal",
                      "margin-gp", "value-gp", "margin-classifier", "value-nogp", "filters"]
    assert stages == list(STAGES["pusht"])
    assert set(pt["wm"]["probe_r2"]) == {"agent_x", "agent_y", "block_x", "block_y",
                                         "block_cos", "block_sin"}
    assert pt["demos"]["policy"] == "pusht_demo" and pt["collect"]["steps"] > 0
    rows = pt["filters"]["rows"]
    assert [r["row"] for r in rows][:2] == ["none", "gp/lr"]
    assert {r["value"] for r in rows} == {"gp", "nogp"}  # no oracle, no reference ε, no seeds
    assert all(r["latency_ms"] >= 0 for r in rows)
    assert "value/critic_loss" in pt["value-gp"]["last_log"]
    assert [r["target"].split()[0] for r in metrics["targets"]][5:] == ["pusht"] * 3
    report = (out / "report.md").read_text()
    assert "## pusht (pusht-keepout)" in report and "Table 9" not in report
    assert "scored with the privileged label" in report
    for name in ("pusht_frames.png", "pusht_filters_trajectories.png",
                 "pusht_filters_episode.gif", "pusht_wm_open_loop.png"):
        assert (out / name).is_file(), name
    from latentshield.data import EpisodeStore

    with EpisodeStore.open(work / "pusht" / "collect" / "store") as store:
        assert store.spec["max_steps"] == DemoConfig.tiny().for_experiment("pusht").max_steps


@pytest.mark.slow
def test_tiny_pusht_anysafe_demo_end_to_end(tmp_path):
    pytest.importorskip("gym_pusht")
    out, work = tmp_path / "report", tmp_path / "work"
    result = CliRunner().invoke(main, ["demo", "--preset", "tiny", "--experiments",
                                       "pusht-anysafe", "--out", str(out), "--work", str(work)])
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    pa = metrics["pusht_anysafe"]
    assert [r["stage"] for r in metrics["stages"]] == [
        "collect", "demos", "policy", "merge", "wm", "proj", "calibrate", "value-cond",
        "closed-loop"] == list(STAGES["pusht-anysafe"])
    cl = pa["closed-loop"]
    assert cl["radii"] == [40.0, 60.0, 80.0] and set(cl["rows"]) == {"40", "60", "80"}
    assert all(0.0 <= r["filter"]["clear_rate"] <= r["filter"]["kept_rate"] <= 1.0
               for r in cl["rows"].values())
    assert metrics["targets"][-1]["target"].startswith("pusht-anysafe")
    report = (out / "report.md").read_text()
    assert "## pusht-anysafe (pusht-anysafe)" in report and "ε [px]" in report
    for name in ("pusht-anysafe_frames.png", "pusht-anysafe_calibration.png"):
        assert (out / name).is_file(), name
