"""The demo runs every existing stage end to end (tiny preset), caches stages, reports."""

import json

import pytest
from click.testing import CliRunner

from latentshield.cli import main
from latentshield.demo import DemoConfig, cached_stage


def test_tiny_demo_end_to_end_and_cached_rerun(tmp_path):
    out, work = tmp_path / "report", tmp_path / "work"
    args = ["demo", "--preset", "tiny", "--out", str(out), "--work", str(work)]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    for key, env in (("latent_cbf", "dubins-gap"), ("anysafe", "dubins-anysafe")):
        m = metrics[key]
        assert m["env"] == env
        assert m["collect"]["episodes"] == DemoConfig.tiny().episodes
        assert m["gt"]["converged"] and m["gt"]["residual"] < 1e-5
    wm = metrics["anysafe"]["wm"]
    assert set(wm["probe_r2"]) == {"x", "y", "cos", "sin"} and 0 <= wm["recon_mse"] < 1
    for name in ("latent-cbf_frames.png", "latent-cbf_gt_value.png", "anysafe_frames.png",
                 "anysafe_gt_value.png", "anysafe_wm_open_loop.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (out / "report.md").read_text()
    assert "dubins-gap" in report and "dubins-anysafe" in report
    assert all(not row["cached"] for row in metrics["stages"])

    again = CliRunner().invoke(main, args)
    assert again.exit_code == 0, again.output
    rerun = json.loads((out / "metrics.json").read_text())
    assert all(row["cached"] for row in rerun["stages"])


def test_cached_stage_reruns_on_changed_key_or_missing_record(tmp_path):
    calls = []

    def run(folder):
        calls.append(folder)
        return {"value": len(calls)}

    m1, skipped1 = cached_stage(tmp_path / "s", {"a": 1}, run)
    m2, skipped2 = cached_stage(tmp_path / "s", {"a": 1}, run)
    m3, skipped3 = cached_stage(tmp_path / "s", {"a": 2}, run)
    assert (skipped1, skipped2, skipped3) == (False, True, False)
    assert m1["value"] == m2["value"] == 1 and m3["value"] == 2
    (tmp_path / "s" / "stage.json").write_text("{not json")
    _, skipped4 = cached_stage(tmp_path / "s", {"a": 2}, run)
    assert not skipped4 and len(calls) == 3


def test_bad_demo_config():
    with pytest.raises(ValueError, match="unknown demo preset"):
        DemoConfig.preset_named("huge")
    with pytest.raises(ValueError, match="episodes"):
        DemoConfig("x", episodes=0, max_steps=1, image_size=16, grid=5, gamma=0.9)
