"""The demo runs the whole pipeline end to end (tiny preset), caches stages, reports."""

import json

import pytest
from click.testing import CliRunner

from latentshield.cli import main
from latentshield.demo import STAGE_FILE, DemoConfig, cached_stage, resume_attempt, run_demo
from latentshield.demo.experiments import STAGES

PNG = b"\x89PNG\r\n\x1a\n"

ANYSAFE_STAGES = ["collect", "gt", "wm", "proj", "calibrate", "value-cond", "value-fixed",
                  "closed-loop"]
LATENT_CBF_STAGES = ["collect", "gt", "demos", "policy", "rollouts", "merge", "wm", "nominal",
                     "margin-gp", "value-gp", "margin-classifier", "value-nogp", "value-gp-s1",
                     "bench", "filters", "gt-ws", "margin-gp-ws", "value-gp-ws", "filters-ws"]


def _stages(metrics, exp):
    return [row["stage"] for row in metrics["stages"] if row["experiment"] == exp]


def _check_value(v):
    assert set(v["grid"]) >= {"recall", "fpr", "precision", "f1", "balanced_accuracy"}
    assert 0.0 <= v["safe_rate"] <= 1.0 and v["n_starts"] == DemoConfig.tiny().eval_starts
    assert v["train"]["updates"] == v["updates"]


def _check_work(work):
    """Every stage folder holds its record and outputs, and they parse."""
    from latentshield.data import EpisodeStore
    from latentshield.margins.run import load_margin
    from latentshield.policies.diffusion import load_diffusion_policy
    from latentshield.reach.run import load_value_run
    from latentshield.worldmodels.registry import load_world_model

    for exp, stages in (("anysafe", ANYSAFE_STAGES), ("latent-cbf", LATENT_CBF_STAGES)):
        for stage in stages:
            record = json.loads((work / exp / stage / STAGE_FILE).read_text())
            assert record["metrics"]["stage_seconds"] >= 0
        for stage in ("collect", "demos", "rollouts", "merge", "nominal"):
            if (work / exp / stage).is_dir():
                with EpisodeStore.open(work / exp / stage / "store") as store:
                    assert len(store) > 0
        load_world_model(work / exp / "wm" / "run")
    for margin in ("anysafe/proj", "latent-cbf/margin-classifier", "latent-cbf/margin-gp"):
        load_margin(work / margin / "run")
        json.loads((work / margin / "run" / "metrics.json").read_text())
    for value in ("anysafe/value-cond", "anysafe/value-fixed", "latent-cbf/value-gp",
                  "latent-cbf/value-nogp"):
        load_value_run(work / value / "run")
        json.loads((work / value / "run" / "metrics.json").read_text())
    load_diffusion_policy(work / "latent-cbf" / "policy" / "run")
    json.loads((work / "anysafe" / "calibrate" / "calibration.json").read_text())
    json.loads((work / "latent-cbf" / "filters" / "metrics.json").read_text())
    bench = json.loads((work / "latent-cbf" / "bench" / "filter_speed.json").read_text())
    from latentshield.precision import native_bfloat16

    precisions = ("float32", "bfloat16") if native_bfloat16("cpu") else ("float32",)
    assert {(r["kind"], r["critic"], r["precision"]) for r in bench["rows"]} == {
        (k, c, p) for k, c in (("model_free", "plain"), ("model_free", "split"),
                               ("model_based", "plain")) for p in precisions}


def test_tiny_demo_end_to_end_and_cached_rerun(tmp_path):
    out, work = tmp_path / "report", tmp_path / "work"
    args = ["demo", "--preset", "tiny", "--out", str(out), "--work", str(work)]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["preset"] == "tiny" and metrics["seed"] == 0
    assert metrics["jobs"] == 2 and metrics["wall_seconds"] > 0  # the CLI's default: concurrent
    tiny = DemoConfig.tiny()
    # no preset trains its world models with the simulator's state, and the report says so
    assert not tiny.wm_aux_state and metrics["image_only"] is True
    assert "World models: **image-only**" in (out / "report.md").read_text()
    for key, env in (("latent_cbf", "dubins-gap"), ("anysafe", "dubins-anysafe")):
        m = metrics[key]
        assert m["env"] == env
        assert m["collect"]["episodes"] == tiny.episodes
        assert m["gt"]["converged"] and m["gt"]["residual"] < 1e-5
        wm = m["wm"]
        assert set(wm["probe_r2"]) == {"x", "y", "cos", "sin"} and 0 <= wm["recon_mse"] < 1
    assert _stages(metrics, "anysafe") == ANYSAFE_STAGES
    assert _stages(metrics, "latent-cbf") == LATENT_CBF_STAGES
    for exp, ran in (("anysafe", ANYSAFE_STAGES), ("latent-cbf", LATENT_CBF_STAGES)):
        assert [s for s in STAGES[exp] if s in ran] == ran  # the declared order holds
    from latentshield.precision import native_bfloat16

    bench = metrics["latent_cbf"]["bench"]
    assert bench["model_free/split/float32_ms"] > 0
    if native_bfloat16("cpu"):  # bfloat16 rows only where the CPU runs it natively
        assert bench["precisions"] == "both" and bench["model_free/split/bfloat16_ms"] > 0
    else:
        assert bench["precisions"] == "float32" and not any("bfloat16" in k for k in bench)
    assert metrics["wm_precision"] == "float32"  # the tiny preset's wm_amp is False
    assert (out / "filter_latency.png").read_bytes()[:8] == PNG
    assert "## Filter latency" in (out / "report.md").read_text()

    a = metrics["anysafe"]
    assert a["proj"]["kind"] == "projector" and a["proj"]["pair_mse"] >= 0
    rows = a["calibrate"]["rows"]
    assert [r["radius"] for r in rows] == list(tiny.calib_radii)
    assert any("delta" in r for r in rows)
    for r in rows:
        if "delta" in r:
            assert r["n_pairs"] > 0 and 0 <= r["recall"] <= 1 and 0 <= r["fpr"] <= 1
            assert r["unit"] == "frame" and r["splits"] == tiny.calib_splits
            assert r["recall_p5"] <= r["recall_mean"] and r["confidence"] == 0.9
    loop = a["closed-loop"]
    assert loop["episodes"] == tiny.closed_loop_episodes
    assert set(loop["rows"]) == {f"{r:g}" for r in tiny.calib_radii if
                                 any(c.get("radius") == r and "delta" in c for c in rows)}
    _check_value(a["value-cond"])
    assert a["value-cond"]["conditioned"] and a["value-cond"]["n_problems"] == 2
    _check_value(a["value-fixed"])
    assert a["value-fixed"]["fixed_constraint"] == [0.0, 0.0]

    c = metrics["latent_cbf"]
    assert c["demos"]["episodes"] == tiny.demo_episodes and c["demos"]["policy"] == "mppi"
    assert c["policy"]["finished"] and c["policy"]["checkpoints"]
    n_ckpt = len(c["policy"]["checkpoints"])
    assert c["rollouts"]["episodes"] == n_ckpt * tiny.rollout_episodes
    assert c["merge"]["episodes"] == (tiny.episodes + tiny.demo_episodes
                                      + c["rollouts"]["episodes"])
    assert c["nominal"]["episodes"] == tiny.nominal_episodes
    for kind in ("classifier", "gp"):
        mm = c[f"margin-{kind}"]
        assert mm["kind"] == kind and "f1" in mm and "smoothness_mean" in mm
        assert mm["eval"]["episodes"] == "all"  # the nominal-policy rollouts
    for tag in ("gp", "nogp"):
        _check_value(c[f"value-{tag}"])
        assert c[f"value-{tag}"]["nominal"] != "none"
    names = [row["row"] for row in c["filters"]["rows"]]
    cbf = ["cbf_a0.7", "cbf_a0.85", "cbf_a0.95"]
    assert names == ["none", "gp/lr", *(f"gp/{n}" for n in cbf), "gp@0.2/lr",
                     "gp@0.2/cbf_a0.7", "nogp/lr", *(f"nogp/{n}" for n in cbf), "gp-s1/lr",
                     *(f"gp-s1/{n}" for n in cbf), *[n for n in names if n.startswith("oracle/")]]
    oracle = [n for n in names if n.startswith("oracle/")]
    assert {"oracle/lr@0.2", "oracle/cbf_a0.7@0.2", "oracle/lr@0.05",
            *(f"oracle/{n}@0.05" for n in cbf)} <= set(oracle)
    for row in c["filters"]["rows"]:
        assert row["episodes"] == tiny.filter_episodes and 0 <= row["safety_rate"] <= 1
        assert row["safe_goal_ci"][0] <= row["safe_goal_rate"] <= row["safe_goal_ci"][1]
    by_row = {row["row"]: row for row in c["filters"]["rows"]}
    assert by_row["gp@0.2/cbf_a0.7"]["oracle_row"] == "oracle/cbf_a0.7@0.2"
    assert by_row["gp/lr"]["eps"] == c["filters"]["data_eps"]["gp"]["eps"] >= 0.0
    ws = [row["row"] for row in c["filters-ws"]["rows"]]
    assert ws[:5] == ["none", "gp/lr", *(f"gp/{n}" for n in cbf)]
    assert c["value-gp-ws"]["label_spec"]["fail_outside_bounds"] is True
    _check_work(work)

    figures = [f for figs in metrics["figures"].values() for f in figs.values()]
    expected = {"latent-cbf_frames.png", "latent-cbf_gt_value.png", "latent-cbf_wm_open_loop.png",
                "latent-cbf_margin_classifier.png", "latent-cbf_margin_gp.png",
                "latent-cbf_value_gp.png", "latent-cbf_value_nogp.png",
                "latent-cbf_filters_trajectories.png", "latent-cbf_filters_episode.gif",
                "latent-cbf_filters_ws_trajectories.png", "latent-cbf_filters_ws_episode.gif",
                "anysafe_frames.png", "anysafe_gt_value.png", "anysafe_wm_open_loop.png",
                "anysafe_projector_margin.png", "anysafe_calibration.png",
                "anysafe_value_cond.png", "anysafe_value_fixed.png"}
    assert set(figures) == expected
    for name in expected:
        magic = (out / name).read_bytes()[:8]
        assert magic == PNG if name.endswith(".png") else magic[:6] in (b"GIF89a", b"GIF87a")
    report = (out / "report.md").read_text()
    assert "dubins-gap" in report and "dubins-anysafe" in report
    for text in ("Table III", "Table 8", "Closed-loop filtering", "0.991", "0.924", "tiny"):
        assert text in report
    assert all(f"]({name})" in report for name in expected)
    assert all(not row["cached"] for row in metrics["stages"])

    again = CliRunner().invoke(main, args)
    assert again.exit_code == 0, again.output
    rerun = json.loads((out / "metrics.json").read_text())
    assert [r["stage"] for r in rerun["stages"]] == [r["stage"] for r in metrics["stages"]]
    assert all(row["cached"] for row in rerun["stages"])


def test_until_stops_after_the_stage_and_the_full_run_reuses_it(tmp_path):
    out, work = tmp_path / "report", tmp_path / "work"
    args = ["demo", "--preset", "tiny", "--experiments", "anysafe", "--out", str(out),
            "--work", str(work)]
    r = CliRunner().invoke(main, [*args, "--until", "wm"])
    assert r.exit_code == 0, r.output
    ran = json.loads(r.output[r.output.index("{"):])
    assert ran["until"] == "wm" and ran["out"] is None
    assert [s["stage"] for s in ran["stages"]] == ["collect", "gt", "wm"]
    assert not (out / "report.md").exists() and not (work / "anysafe" / "proj").exists()
    full = run_demo(out, work, DemoConfig.tiny(), ("anysafe",))
    cached = {s["stage"]: s["cached"] for s in full["stages"]}
    assert cached["collect"] and cached["gt"] and cached["wm"] and not cached["proj"]
    assert (out / "report.md").is_file()
    bad = CliRunner().invoke(main, [*args, "--experiments", "both", "--until", "policy"])
    assert bad.exit_code == 2 and "not a stage of anysafe" in bad.output
    with pytest.raises(ValueError, match="not a stage of anysafe; stages of every chosen"):
        run_demo(out, work, DemoConfig.tiny(), ("anysafe",), until="rollouts")


def test_changed_stage_reruns_it_and_everything_downstream_only(tmp_path):
    out, work = tmp_path / "report", tmp_path / "work"
    cfg = DemoConfig.tiny()
    run_demo(out, work, cfg, ("anysafe",))
    assert not (out / "filter_latency.png").exists()
    # a downstream parameter: the stage that uses it and the stages that read its output (the
    # closed loop uses the calibrated δ; the values learn with the nominal δ, so they stay
    # cached); a bench JSON adds its figure
    bench = {"device": "cpu", "threads": 2, "rows": [
        {"kind": "model_free", "critic": "split", "precision": "float32", "samples": n,
         "median_ms": ms, "p95_ms": ms} for n, ms in ((10, 1.0), (3800, 40.0))]}
    (tmp_path / "bench.json").write_text(json.dumps(bench))
    m = run_demo(out, work, DemoConfig.preset_named("tiny", calib_alpha=0.1), ("anysafe",),
                 bench=tmp_path / "bench.json")
    assert {r["stage"] for r in m["stages"] if not r["cached"]} == {"calibrate", "closed-loop"}
    assert m["anysafe"]["calibrate"]["alpha"] == 0.1
    assert (out / "filter_latency.png").read_bytes()[:8] == PNG
    assert "filter_latency.png" in (out / "report.md").read_text()
    assert "| model_free split float32 | 1 | 40 |" in (out / "report.md").read_text()
    (tmp_path / "bad.json").write_text(json.dumps({"ms_per_call": {}}))
    with pytest.raises(ValueError, match="rows"):
        run_demo(out, work, DemoConfig.preset_named("tiny", calib_alpha=0.1), ("anysafe",),
                 bench=tmp_path / "bad.json")
    # an upstream parameter: that stage and everything below it
    m = run_demo(out, work, DemoConfig.preset_named("tiny", calib_alpha=0.1, margin={"steps": 30}),
                 ("anysafe",))
    assert {r["stage"] for r in m["stages"] if not r["cached"]} == {
        "proj", "calibrate", "value-cond", "value-fixed", "closed-loop"}
    # a killed stage (no record) re-runs; the stages after it are still valid
    (work / "anysafe" / "value-cond" / STAGE_FILE).unlink()
    m = run_demo(out, work, DemoConfig.preset_named("tiny", calib_alpha=0.1, margin={"steps": 30}),
                 ("anysafe",))
    assert {r["stage"] for r in m["stages"] if not r["cached"]} == {"value-cond"}


def test_reproduce_runs_the_pipeline_with_a_device(tmp_path):
    runner = CliRunner()
    help_text = runner.invoke(main, ["reproduce", "--help"]).output
    assert "not measured yet" in help_text and "--device" in help_text
    result = runner.invoke(main, ["reproduce", "anysafe", "--preset", "tiny", "--device", "cpu",
                                  "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    metrics = json.loads((tmp_path / "report" / "metrics.json").read_text())
    assert metrics["device"] == "cpu" and "latent_cbf" not in metrics
    assert _stages(metrics, "anysafe") == ANYSAFE_STAGES
    assert (tmp_path / "work" / "anysafe" / "value-fixed" / STAGE_FILE).is_file()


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


def test_cached_stage_marks_a_retry_of_an_interrupted_attempt_resumable(tmp_path):
    seen = []

    def killed(folder):
        seen.append(resume_attempt(folder))
        raise KeyboardInterrupt

    def finish(folder):
        seen.append(resume_attempt(folder))
        return {}

    with pytest.raises(KeyboardInterrupt):
        cached_stage(tmp_path / "s", {"a": 1}, killed)
    cached_stage(tmp_path / "s", {"a": 1}, finish)  # same key: resume
    with pytest.raises(KeyboardInterrupt):
        cached_stage(tmp_path / "t", {"a": 1}, killed)
    cached_stage(tmp_path / "t", {"a": 2}, finish)  # another key: start afresh
    assert seen == [False, True, False, False]


def test_demo_presets():
    paper = DemoConfig.paper()
    assert (paper.image_size, paper.episodes, paper.demo_episodes, paper.device) == (
        128, 4000, 200, "cuda")
    assert {paper.wm_preset, paper.margin_preset, paper.value_preset, paper.policy_preset} == {
        "paper"}
    # the quick diffusion policy's own 6,000 steps (2,000 reached the goal in 48 % of
    # episodes) with an image encoder of depth 8 (goal 0.95 against 0.98 at 16, docs/pipeline.md)
    quick = DemoConfig.quick()
    assert dict(quick.policy) == {"cnn_depth": 8} and dict(quick.value_cond) == {"updates": 12000}
    from latentshield.policies.diffusion import DiffusionPolicyConfig

    assert DiffusionPolicyConfig.quick().steps == 6000
    assert quick.filter_eps is None and quick.value_seeds == (0, 1) and quick.workspace
    assert DemoConfig.preset_named("paper", device="cpu").device == "cpu"


def test_bad_demo_config():
    with pytest.raises(ValueError, match="unknown demo preset"):
        DemoConfig.preset_named("huge")
    with pytest.raises(ValueError, match="episodes"):
        DemoConfig("x", episodes=0, max_steps=1, image_size=16, grid=5, gamma=0.9)
    with pytest.raises(ValueError, match="calib_alpha"):
        DemoConfig("x", episodes=1, max_steps=1, image_size=16, grid=5, gamma=0.9,
                   calib_alpha=0.0)
    # refused before any training, not in the last stage
    for bad, match in (({"filter_alphas": (0.7, 1.5)}, r"\[0, 1\]"),
                       ({"filter_eps": float("nan")}, "filter_eps"),
                       ({"filter_eps_quantile": 2.0}, "filter_eps_quantile"),
                       ({"value_seeds": (0, 0)}, "value_seeds"),
                       ({"oracle_eps": (0.0,)}, "oracle_eps"),
                       ({"calib_confidence": 1.0}, "calib_confidence"),
                       ({"closed_loop_episodes": 0}, "closed_loop_episodes")):
        with pytest.raises(ValueError, match=match):
            DemoConfig.preset_named("tiny", **bad)


def test_concurrent_experiment_failure_raises_with_the_child_traceback(tmp_path):
    work = tmp_path / "work"
    work.write_text("not a folder")  # every stage of every experiment fails to make its folder
    with pytest.raises(RuntimeError, match=r"failed:[\s\S]*(anysafe|latent-cbf) ---[\s\S]*Error"):
        run_demo(tmp_path / "report", work, DemoConfig.tiny(), jobs=2)
    with pytest.raises(ValueError, match="jobs"):
        run_demo(tmp_path / "report", tmp_path / "w2", DemoConfig.tiny(), jobs=0)


def test_experiment_processes_do_not_outlive_a_killed_demo(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    script = (
        "import sys\n"
        "from latentshield.demo import DemoConfig, run_demo\n"
        "run_demo(sys.argv[1] + '/report', sys.argv[1] + '/work',\n"
        "         DemoConfig.preset_named('tiny', wm={'steps': 100000}), jobs=2)\n")
    parent = subprocess.Popen([sys.executable, "-c", script, str(tmp_path)])
    try:
        deadline = time.monotonic() + 120
        children: list[int] = []
        while time.monotonic() < deadline and len(children) < 2:
            time.sleep(0.5)
            out = subprocess.run(["pgrep", "-P", str(parent.pid)], capture_output=True,
                                 text=True).stdout.split()
            children = [int(c) for c in out]
        assert len(children) >= 2, "the experiment processes did not start"
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        deadline = time.monotonic() + 30
        alive = children
        while alive and time.monotonic() < deadline:
            time.sleep(0.5)
            alive = [c for c in alive if _running(c)]
        assert not alive, f"experiment processes {alive} outlived the killed demo"
    finally:
        if parent.poll() is None:
            parent.kill()


def _running(pid: int) -> bool:
    import os

    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie has exited already
        return open(f"/proc/{pid}/stat").read().split()[2] != "Z"
    except OSError:
        return False


def test_demo_cli_wm_aux_state_flag_overrides_the_preset(tmp_path, monkeypatch):
    import latentshield.demo as demo_pkg

    seen = {}

    def fake_run_demo(out, work, cfg, experiments, **kw):
        seen["cfg"] = cfg
        return {"wall_seconds": 0.0, "stages": []}

    monkeypatch.setattr(demo_pkg, "run_demo", fake_run_demo)
    for flag, want in (("--no-wm-aux-state", False), ("--wm-aux-state", True), (None, False)):
        args = ["demo", "--preset", "tiny", "--out", str(tmp_path / f"r{want}{flag}"),
                "--work", str(tmp_path / f"w{want}{flag}")] + ([flag] if flag else [])
        result = CliRunner().invoke(main, args)
        assert result.exit_code == 0, result.output
        assert seen["cfg"].wm_aux_state is want
        assert seen["cfg"].replace(wm_aux_state=False) == DemoConfig.tiny()
