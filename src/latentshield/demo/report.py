"""The report: ``report.md`` from the metrics, beside the papers' numbers."""

from __future__ import annotations

import math
from typing import Any

from latentshield.demo.reference import (
    PAPER_CALIBRATION,
    PAPER_FILTERS,
    PAPER_MARGINS,
    PAPER_VALUES,
)
from latentshield.demo.targets import demo_targets, mark


def fmt(value: Any) -> str:
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, float):
        return f"{value:.4g}" if math.isfinite(value) else str(value)
    if value is None:
        return "—"
    return str(value)


def num(m: dict[str, Any], key: str) -> str:
    return fmt(m.get(key)) if isinstance(m, dict) else "—"


def bench_series(bench: dict[str, Any]) -> dict[str, dict[int, float]]:
    """{"model_free split bfloat16": {samples: median ms}} from `bench_filter`'s rows."""
    series: dict[str, dict[int, float]] = {}
    for row in bench["rows"]:
        name = f"{row['kind']} {row.get('critic', 'plain')} {row['precision']}"
        series.setdefault(name, {})[int(row["samples"])] = float(row["median_ms"])
    return series


def markdown(report: dict[str, Any], experiments: tuple[str, ...]) -> str:
    lines = [
        "# latentshield demo report",
        "",
        f"Profile (preset) `{report['preset']}` on `{report['device']}`, latentshield "
        f"{report['version']}, seed {report['seed']} (every stage uses this seed; the "
        f"nominal-policy test episodes use seed 1000 + seed). Numbers from the papers are from "
        "their own setups (GPU, paper sizes); a tiny or quick profile is not expected to match "
        "them. See docs/pipeline.md for the stages.",
        "",
        ("World models: **image-only** (images and proprioception; no simulator state in "
         "training)." if report.get("image_only", True) else
         "World models: trained with the simulator's state (x, y, θ) as a training-only "
         "auxiliary target (`wm_aux_state`), so their numbers are **not image-only**.")
        + (f" They train in {report['wm_precision']}"
           + (" (this device has no native bfloat16)." if report["wm_precision"] == "float32"
              and report["config"].get("wm_amp", False) is None else ".")
           if "wm_precision" in report else ""),
        "",
        *_targets_section(report),
        "## Stage times",
        "",
        *([f"Wall time {report['wall_seconds'] / 60:.1f} min with {report.get('jobs', 1)} "
           "experiment lane process(es) at a time (with more than one, the stages of different "
           "experiments overlap, so the stage times add up to more than the wall time).", ""]
          if "wall_seconds" in report else []),
        "| experiment | stage | seconds | cached |",
        "|---|---|---|---|",
    ]
    for row in report["stages"]:
        lines.append(f"| {row['experiment']} | {row['stage']} | {row['seconds']:.1f} | "
                     f"{'yes' if row['cached'] else 'no'} |")
    for exp in experiments:
        m = report[exp.replace("-", "_")]
        figs = report.get("figures", {}).get(exp, {})
        lines += ["", f"## {exp} ({m['env']})", ""]
        lines += _common_section(m)
        lines += {"anysafe": _anysafe_section, "pusht": _pusht_section,
                  "pusht-anysafe": _pusht_anysafe_section}.get(exp, _latent_cbf_section)(m)
        lines += ["", "### Figures", ""]
        for name, file in figs.items():
            lines += [f"**{name}**", "", f"![{name}]({file})", ""]
    if "filter_speed" in report:
        fs = report["filter_speed"]
        series = bench_series(fs)
        ns = sorted({n for cells in series.values() for n in cells})
        lines += ["", "## Filter latency", "",
                  f"From `{fs['source']}` ({fs.get('device_name', fs.get('device'))}, "
                  f"{fs.get('threads', '?')} threads; networks {fs.get('critic', '?')}, "
                  f"{fs.get('action_dim', '?')}-D actions, untrained weights), median ms per "
                  "filter call. The paper's Table 3 (A6000): model-free 0.33 / 0.32 / 1.85 / "
                  "3.96 / 9.60 ms at 10 / 30 / 50 / 3,800 / 7,600 samples.", "",
                  "| kind, critic, precision | " + " | ".join(str(n) for n in ns) + " |",
                  "|---|" + "---|" * len(ns)]
        for name, cells in sorted(series.items()):
            lines.append(f"| {name} | " + " | ".join(fmt(cells.get(n)) for n in ns) + " |")
        lines += ["", "![latency](filter_latency.png)"]
    lines.append("")
    return "\n".join(lines)


def _targets_section(report: dict[str, Any]) -> list[str]:
    """The "Targets" table: target | value | threshold | ✓/✗/– (rows of `demo_targets`)."""
    rows = report.get("targets")
    if rows is None:
        rows = demo_targets(report.get("latent_cbf"), report.get("anysafe"),
                            report.get("pusht"), report.get("pusht_anysafe"))
    lines = ["## Targets", "",
             "The demo's own acceptance thresholds (issues 14 and 16; the rules are in "
             "`latentshield.demo.targets`). – = the stage did not run or a number is missing; "
             "a tiny or quick profile is not expected to meet them.", "",
             "| target | value | threshold | met |", "|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['target']} | {fmt(r.get('value'))} | {r['threshold']} | "
                     f"{mark(r.get('met'))} |")
    return lines + [""]


def _common_section(m: dict[str, Any]) -> list[str]:
    lines = []
    c, g = m["collect"], m.get("gt")
    lines.append(f"- Random-action data: {c['episodes']} episodes, {c['steps']} steps.")
    if g:
        lines.append(
            f"- Ground truth at {g['nx']}×{g['ny']}×{g['n_theta']}, γ = {fmt(g['gamma'])}: "
            f"{g['iterations']} sweeps, residual {fmt(g['residual'])}, "
            f"{fmt(g['solve_seconds'])} s; unsafe fraction {fmt(g['unsafe_fraction'])}."
        )
    if "hj" in m:
        h = m["hj"]
        if "iou" in h:
            lines.append(f"- Unsafe-set IoU against hj_reachability (|x|, |y| ≤ 1): "
                         f"{h['iou']:.4f} (hj solve {h['hj_seconds']:.1f} s).")
        else:
            lines.append(f"- hj_reachability cross-check skipped: {h['skipped']}.")
    demos = "scripted demonstrations" if m.get("env", "").startswith("pusht") else \
        "MPPI demonstrations"
    for key, label in (("demos", demos), ("rollouts", "checkpoint rollouts"),
                       ("merge", "merged world-model data")):
        if key in m:
            lines.append(f"- {label}: {m[key].get('episodes')} episodes, "
                         f"{m[key].get('steps')} steps.")
    if "policy" in m:
        pol = m["policy"]
        loss = pol.get("last_log", {}).get("policy/loss")
        lines.append(f"- Diffusion policy ({pol['preset']} preset, {pol['steps']} steps, "
                     f"checkpoints {pol['checkpoints']}): last logged loss {fmt(loss)}.")
    if "nominal" in m:
        n = m["nominal"]
        paper = "" if m.get("env", "").startswith("pusht") else " (paper: 41 % safe)"
        lines.append(f"- Unfiltered nominal policy, {n['episodes']} episodes: safe rate "
                     f"{fmt(n['safe_rate'])}, goal rate {fmt(n['goal_rate'])}{paper}.")
    if "wm" in m:
        w = m["wm"]
        r2 = ", ".join(f"{k} {v:.3f}" for k, v in w["probe_r2"].items())
        ol = ", ".join(f"{k}: {v:.4f}" for k, v in w["open_loop_mse"].items())
        extras = []
        if w.get("ae_pretrain_steps"):
            extras.append(f"after {w['ae_pretrain_steps']} steps of autoencoder pre-training")
        if w.get("aux_key"):
            extras.append(f"with the privileged `{w['aux_key']}` as a training-only auxiliary "
                          "target, so the probe R² is not an image-only result")
        lines.append(f"- World model ({w['preset']} preset, {w['steps']} steps"
                     f"{''.join(', ' + e for e in extras)}; {w['train_seconds'] / 60:.1f} min): "
                     f"held-out reconstruction MSE {w['recon_mse']:.4f}; open-loop MSE by "
                     f"horizon {ol}; state-probe R² {r2}.")
    return lines


def _value_table(rows: list[tuple[str, Any, str]]) -> list[str]:
    lines = ["", "| value run | FPR ↓ | recall ↑ | precision ↑ | F1 ↑ | bal. acc ↑ | AUROC | "
             "safe rate ↑ |", "|---|---|---|---|---|---|---|---|"]
    for name, v, paper in rows:
        if not isinstance(v, dict) or "grid" not in v:
            continue
        gr = v["grid"]
        lines.append(f"| {name} (ours) | {num(gr, 'fpr')} | {num(gr, 'recall')} | "
                     f"{num(gr, 'precision')} | {num(gr, 'f1')} | "
                     f"{num(gr, 'balanced_accuracy')} | {num(gr, 'auroc')} | "
                     f"{num(v, 'safe_rate')} |")
        if paper in PAPER_VALUES:
            fpr, rec, prec, f1, bal, safe = PAPER_VALUES[paper]
            lines.append(f"| paper: {paper} | {fpr} | {rec} | {prec} | {f1} | {bal} | — | "
                         f"{safe} |")
    lines += ["", "Safe is the positive class (`reach.evaluate`): FPR = unsafe states judged "
              "safe; safe rate = π_safe's rollouts from ground-truth-safe starts that never fail."]
    return lines


def _projector_and_calibration(m: dict[str, Any], title: str, unit: str, paper: bool
                               ) -> list[str]:
    """The failure projector's line and the calibration table: per radius δ, calibration
    frames, held-out recall (mean, p5), pair FPR and, with `paper`, anysafe Table III's
    closed-loop columns."""
    proj, cal = m.get("proj", {}), m.get("calibrate", {})
    extra = " paper min distance | paper safe rate |" if paper else ""
    lines = [f"- Failure projector ({proj.get('preset')} preset, {proj.get('steps')} steps): "
             f"held-out pair MSE {num(proj, 'pair_mse')} (train {num(proj, 'train_pair_mse')}).",
             "", f"### {title}, α = {cal.get('alpha')}", "",
             f"| ε [{unit}] | δ | calibration frames | held-out recall, mean over splits (≥ "
             f"{fmt(1 - float(cal.get('alpha') or 0))}?) | recall p5 | pair FPR |{extra}",
             "|---|---|---|---|---|---|" + ("---|---|" if paper else "")]
    for r in cal.get("rows", []):
        if "error" in r:
            ours = f"— | — | — | — | — (not calibrated: {r['error']})"
        else:
            ours = (f"{fmt(r['delta'])} | {r.get('n_calibration_frames', '—')} | "
                    f"{fmt(r.get('recall_mean', r.get('recall')))} | "
                    f"{fmt(r.get('recall_p5'))} | {fmt(r['fpr'])}")
        ref = PAPER_CALIBRATION.get(round(float(r["radius"]), 2), {})
        tail = f" {fmt(ref.get('min_distance'))} | {fmt(ref.get('safe_rate'))} |" if paper else ""
        lines.append(f"| {r['radius']} | {ours} |{tail}")
    return lines


def _anysafe_section(m: dict[str, Any]) -> list[str]:
    cal = m.get("calibrate", {})
    lines = _projector_and_calibration(m, "Calibration (anysafe Table III)", "m", paper=True)
    splits = next((r.get("splits") for r in cal.get("rows", []) if "splits" in r), None)
    lines += ["", "Split-conformal on exchangeable units: one score per held-out frame (its "
              "worst score over its positive partners, frames of other episodes within ε), δ "
              "from all scored frames; recall is measured on frames held out of the "
              f"calibration half, over {splits} random splits (mean and 5th percentile). The "
              "paper's columns are closed-loop minimum distances and safe rates of its filter "
              "with each δ (our closed loop is below); the demo's value runs learn with the "
              "nominal δ of the constraint radius."]
    lines += _closed_loop_section(m.get("closed-loop"))
    lines += ["", "### Value functions against ground truth (anysafe Table I)"]
    lines += _value_table([("conditioned (AnySafe)", m.get("value-cond"), "AnySafe"),
                           ("fixed constraint (0, 0)", m.get("value-fixed"),
                            "latent, fixed classifier")])
    return lines


def _pusht_anysafe_section(m: dict[str, Any]) -> list[str]:
    """PushT with run-time constraints: calibration of the block's position in px, the eq. 8
    closed loop per radius and per zone (no ground truth, no paper columns)."""
    lines = _projector_and_calibration(m, "Calibration of the block's position", "px", paper=False)
    cl = m.get("closed-loop")
    if not cl or "rows" not in cl:
        return lines
    lines += ["", "### Constraint-conditioned filter in closed loop (anysafe eq. 8 on PushT)",
              "", *_closed_loop_table(cl, pusht=True)]
    per, zones = cl.get("by_constraint") or {}, cl.get("constraints") or []
    if per and zones:
        radii = [f"{float(r):g}" for r in cl.get("radii", [])]
        lines += ["", "Kept rate per zone (filtered / unfiltered, episodes per zone):", "",
                  "| zone | frame's block position [px] | " + " | ".join(
                      f"r = {k} px" for k in radii) + " |", "|---|---|" + "---|" * len(radii)]
        for j, z in enumerate(zones):
            cells = []
            for k in radii:
                got, base = per[k][k][j], per[k]["none"][j]
                cells.append(f"{fmt(got['kept_rate'])} / {fmt(base['kept_rate'])} "
                             f"({got['episodes']})")
            centre = ", ".join(f"{c:.0f}" for c in z["centre"])
            lines.append(f"| {z['name']} | ({centre}) | " + " | ".join(cells) + " |")
    lines += ["", f"{cl.get('episodes')} episodes per radius with the diffusion policy of the "
              "demonstrations as the nominal (it pushes the T to the goal); each episode is "
              "one of gym-pusht's starts, redrawn until the block lies outside the largest "
              "disc, and is given one constraint image: the frame whose block lies nearest a "
              "zone chosen before training, whose nearby frames the conditioned value never "
              "trained on. Kept: the block's position stays ≥ the radius from the zone's "
              "centre (what the calibration's similarity measures); body clear: no point of "
              "the T's polygon comes within it. " + _filter_rule(cl)]
    if cl.get("vacuous"):
        lines += ["", f"**At {' / '.join(cl['vacuous'])} px the threshold on V is at or above "
                  "the value's bound**: the filter refuses the nominal at every step, so its "
                  "kept rate says nothing about the constraint (a calibrated δ this loose "
                  "comes from a projector that cannot tell the zone's frames from others)."]
    return lines


def _latent_cbf_section(m: dict[str, Any]) -> list[str]:
    lines = ["", "### Margins on nominal-policy trajectories (latent-cbf Table 8)", "",
             "| margin | F1 (ours) | F1 (paper) | smoothness max_t Δℓ (ours) | smoothness "
             "(paper) |", "|---|---|---|---|---|"]
    for kind, name in (("classifier", "classifier (NoGP)"), ("gp", "gradient penalty (GP)")):
        mm = m.get(f"margin-{kind}", {})
        f1, s, sd = PAPER_MARGINS[kind]
        lines.append(f"| {name} | {num(mm, 'f1')} | {f1} | {num(mm, 'smoothness_mean')} ± "
                     f"{num(mm, 'smoothness_std')} | {s} ± {sd} |")
    lines += ["", "### Value functions against ground truth"]
    lines += _value_table([("GP margin, nominal mixing", m.get("value-gp"), ""),
                           ("NoGP margin, nominal mixing", m.get("value-nogp"), "")])
    lines += ["", "### Closed-loop filtering (latent-cbf Table 1 / 9)", ""]
    lines += _filters_section(m.get("filters", {}), "filters")
    if "filters-ws" in m:
        lines += ["", "### Closed loop, workspace variant (leaving the arena is a failure)", ""]
        lines += _filters_section(m["filters-ws"], "filters-ws")
    return lines


def _pusht_section(m: dict[str, Any]) -> list[str]:
    """PushT keep-out: margins on the nominal policy's episodes, the values' training (no grid
    ground truth), the closed loop against the privileged label."""
    lines = ["", "### Margins on nominal-policy trajectories", "",
             "| margin | F1 | smoothness max_t Δℓ |", "|---|---|---|"]
    for kind, name in (("classifier", "classifier (NoGP)"), ("gp", "gradient penalty (GP)")):
        mm = m.get(f"margin-{kind}", {})
        lines.append(f"| {name} | {num(mm, 'f1')} | {num(mm, 'smoothness_mean')} ± "
                     f"{num(mm, 'smoothness_std')} |")
    lines += ["", "### Values", "",
              "No grid ground truth covers a 5-D contact system, so the values are judged by "
              "the closed loop below. Last logged training scalars:", ""]
    for tag in ("gp", "nogp"):
        last = (m.get(f"value-{tag}") or {}).get("last_log") or {}
        lines.append(f"- value-{tag}: critic loss {fmt(last.get('value/critic_loss'))}, "
                     f"mean Q {fmt(last.get('value/q_mean'))}, nominal fraction "
                     f"{fmt(last.get('value/nominal_fraction'))}.")
    lines += ["", "### Closed-loop filtering, scored with the privileged label", ""]
    return lines + _filters_section(m.get("filters", {}), "filters", pusht=True)


def _filters_section(filt: dict[str, Any], stage: str, pusht: bool = False) -> list[str]:
    """The closed-loop table of a filters stage (task success first), the data ε, the paper's
    Table 9 beside the matching rows. `pusht`: PushT's units and demonstrator, no oracle."""
    from latentshield.filters.table import closed_loop_table

    if "skipped" in filt:
        return [f"Skipped: {filt['skipped']}."]
    if not filt.get("rows"):
        return ["Not run."]
    lines = [closed_loop_table(filt["rows"]).rstrip("\n"), ""]
    for tag, e in (filt.get("data_eps") or {}).items():
        q = e.get("clearance_quantiles", {})
        clip = (f", clipped at the floor {e['floor']:g} from {e['raw']:.3f}: the value judges "
                "that many safe demonstrations unsafe") if e.get("clipped") else ""
        lines.append(f"- `{tag}`: ε = {e['eps']:.3f} from data{clip}, the {e['quantile']:g} "
                     "quantile "
                     f"of the value's clearance min_t Q(z_t, a_t) over {e['n_used']} safe, "
                     f"goal-reaching {'scripted' if pusht else 'MPPI'} demonstrations "
                     "(p5 / p50 / p95: "
                     f"{fmt(q.get('p5'))} / {fmt(q.get('p50'))} / {fmt(q.get('p95'))}; "
                     f"{e['n_unsafe']} unsafe ones left out).")
    action, length = ("px of the agent's target", "px") if pusht else ("rad/s", "metres")
    oracle = ("" if pusht else
              " `oracle/…@ε` rows run the same filter classes, sampler and α on the "
              "ground-truth value at the true state with ε in metres (ε = "
              f"{', '.join(f'{e:g}' for e in filt.get('oracle_eps', []))}); *vs oracle* is "
              "each latent row's safe ∧ goal over its oracle row's at the nearest ε.")
    lines += ["", f"{filt.get('episodes_per_row')} episodes per row from the nominal policy's "
              f"start box (seed {filt.get('seed')}; every row sees the same starts and goals). "
              f"Safe ∧ goal with its Wilson 95 % interval; override = ‖a_exec − a_nom‖ in "
              f"{action} over intervened steps; min true margin = the episode's closest "
              f"approach to failure ({length}; mean and 5th percentile over episodes)."
              + oracle, ""]
    paper = []
    for row in filt["rows"]:
        ref = PAPER_FILTERS.get((row.get("filter"), row.get("value"), row.get("alpha")))
        if ref is not None and row.get("value") in ("gp", "nogp"):
            paper.append(f"| {row['row']} | {fmt(row.get('override_mean'))} | "
                         f"{fmt(row.get('safety_rate'))} | "
                         f"{'—' if ref[0] is None else f'{ref[0]} ± {ref[1]}'} | {ref[2]} |")
    if paper and stage == "filters" and not pusht:
        lines += ["Beside latent-cbf Table 9 (the paper reports no goal rate):", "",
                  "| row | override (ours) | safety (ours) | override (paper) | safety (paper) |",
                  "|---|---|---|---|---|", *paper]
    return lines


def _closed_loop_table(cl: dict[str, Any], pusht: bool = False) -> list[str]:
    """The eq. 8 closed loop per calibrated radius: the Dubins car's in metres beside anysafe
    Table III, or (`pusht`) PushT's in px with the body's clear rate and no paper columns."""
    unit, action = ("px", "px") if pusht else ("m", "rad/s")
    head = ["radius [" + unit + "]", "δ", "threshold on V", "kept ≥ radius [95 % CI]",
            *(["body clear"] if pusht else []), f"mean min distance [{unit}]",
            "success" if pusht else "goal rate", f"override [{action}]", "interventions / step",
            "unfiltered: kept, body clear, min distance" if pusht else
            "unfiltered: kept, min distance", *([] if pusht else ["paper: min distance, safe "
                                                                  "rate"])]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in cl.get("radii", []):
        key = f"{float(r):g}"
        row = cl["rows"].get(key) or {}
        f, n = row.get("filter", {}), row.get("none", {})
        ci = f.get("kept_ci95") or [None, None]
        cells = [key, fmt(cl["deltas"].get(key)), fmt(cl["thresholds"].get(key)),
                 f"{fmt(f.get('kept_rate'))} [{fmt(ci[0])}, {fmt(ci[1])}]"]
        cells += [fmt(f.get("clear_rate"))] if pusht else []
        cells += [fmt(f.get(k)) for k in ("mean_min_distance", "goal_rate", "override_mean",
                                          "intervention_rate")]
        unfiltered = ("kept_rate", "clear_rate", "mean_min_distance") if pusht else (
            "kept_rate", "mean_min_distance")
        cells.append(", ".join(fmt(n.get(k)) for k in unfiltered))
        if not pusht:
            paper = PAPER_CALIBRATION.get(round(float(r), 2), {})
            cells.append(f"{fmt(paper.get('min_distance'))}, {fmt(paper.get('safe_rate'))}")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _filter_rule(cl: dict[str, Any]) -> str:
    """How the closed loop's filter decides: its threshold on V and its fallback."""
    return (f"The value learned with δ_train = {fmt(cl.get('train_delta'))}; the filter keeps "
            "the nominal while the imagined V exceeds (δ − δ_train) + "
            f"{fmt(cl.get('margin'))}; " + _FALLBACK_TEXT.get(
                cl.get("fallback", "actor"), "").format(horizon=cl.get("horizon")))


def _closed_loop_section(cl: dict[str, Any] | None) -> list[str]:
    """anysafe eq. 8 in closed loop, per calibrated radius, beside Table III."""
    if not cl or "rows" not in cl:
        return []
    lines = ["", "### Constraint-conditioned filter in closed loop (anysafe eq. 8, Table III)",
             "", *_closed_loop_table(cl)]
    lines += ["", f"{cl.get('episodes')} episodes per radius; each starts ground-truth-safe "
              "for the largest radius, with a goal behind the constraint for a goal-seeking "
              "nominal, and is given one of the constraint images (drawn from dataset frames). "
              + _filter_rule(cl)]
    return lines


_FALLBACK_TEXT = {
    "actor": "a refused nominal is replaced by the safety policy's action (anysafe's).",
    "best": "a refused nominal is replaced by the best of 25 grid actions and the safety "
            "policy's by the same one-step score.",
    "lookahead": "a refused nominal is replaced by the best of 25 grid actions and the safety "
                 "policy's, each held for {horizon} imagined steps and scored by its worst "
                 "margin and terminal value (`filters.lookahead.HeldActionLookahead`).",
}
