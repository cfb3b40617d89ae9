"""The demo's own acceptance targets (issue 14): ✓ / ✗ / – against each threshold.

`demo_targets(latent_cbf, anysafe)` reads the two experiments' sections of ``metrics.json``
(``report["latent_cbf"]``, ``report["anysafe"]``; either may be ``None`` or lack a stage) and
returns one row per target, ``{"target", "value", "threshold", "met"}``. ``value`` is a short
string of the numbers judged (``None`` when missing); ``met`` is ``True`` / ``False``, or
``None`` when the stage did not run or a number is missing or not finite (the report shows "–",
never ✓). The rules:

- **GP margin smoothness**: ``margin-gp.smoothness_mean / margin-classifier.smoothness_mean
  ≤ 0.25`` and ``margin-gp.f1 ≥ 0.95`` (both must hold). A classifier smoothness ≤ 0 leaves the
  ratio undefined → ``None``.
- **anysafe conditioned value**: ``value-cond.grid.f1 ≥ 0.95`` and ``value-cond.safe_rate ≥
  0.90``.
- **CBF safety and override cut**: over the ``filters.rows`` of the main GP value (``value ==
  "gp"``; not the ablations ``gp@…``, ``nogp``, ``gp-s1`` nor the oracle, and not the workspace
  variant ``filters-ws``), a ``sampled_cbf`` row meets it when ``safety_rate ≥ 0.97`` and
  ``override_mean ≤ 0.6 × override_mean`` of that value's ``least_restrictive`` row (a cut of at
  least 40 %; the least-restrictive row with the same ``eps`` if there are several). The row
  reported is the meeting row with the largest cut, or, when none meets it, the safest row
  (ties: the largest cut); ``value`` names its α. No sampled-CBF or least-restrictive row, or a
  least-restrictive override ≤ 0 (no cut to measure) → ``None``.
- **World-model probe R²** (one row per world model, latent-cbf and anysafe):
  ``min(probe_r2["x"], probe_r2["y"]) ≥ 0.95``. Only the position is judged: it is the hard part
  for a linear probe of the latent (the heading's cos / sin are read off far more easily), so
  the minimum over x and y is the binding number.

With a pusht section (``report["pusht"]``, issue 16's acceptance) three more rows:

- **PushT nominal policy**: the unfiltered ``nominal`` episodes' ``goal_rate ≥ 0.5`` (success)
  and ``1 − safe_rate ≥ 0.3`` (it violates the zone often enough to need a filter).
- **PushT sampled CBF**: over every latent ``sampled_cbf`` row of ``filters.rows``, one meets it
  when ``safety_rate ≥ 0.95``, ``safe_goal_rate ≥ 0.8 ×`` the unfiltered row's ``goal_rate``
  and ``safe_goal_rate`` above that of the least-restrictive row of its value (and ε). The row
  reported is a meeting row with the highest ``safe_goal_rate``, else the row with the highest
  ``safe_goal_rate`` among those safe enough, else the safest.
- **PushT world-model probe R²**: the minimum over ``agent_x``, ``agent_y``, ``block_x`` and
  ``block_y`` ≥ 0.9.

With a pusht-anysafe section (``report["pusht_anysafe"]``) one more:

- **PushT run-time constraints**: the ``closed-loop`` stage placed its constraints at ≥ 5
  zones chosen before training (``constraints``) and the conditioned filter's ``kept_rate`` is
  ≥ 0.95 at every calibrated radius (the block's position stays outside the disc; the body's
  ``clear_rate`` is reported beside it, not judged), at no radius ``vacuous`` (a threshold on
  V at or above the value's bound keeps every episode out only by never letting the nominal
  act).
"""

from __future__ import annotations

import math
from typing import Any

SMOOTHNESS_RATIO = 0.25
GP_F1 = 0.95
VALUE_F1 = 0.95
SAFE_RATE = 0.90
CBF_SAFETY = 0.97
OVERRIDE_CUT = 0.40
PROBE_R2 = 0.95
MAIN_VALUE = "gp"
PUSHT_SUCCESS = 0.5
PUSHT_VIOLATION = 0.3
PUSHT_SAFETY = 0.95
PUSHT_KEEP = 0.8
PUSHT_PROBE_R2 = 0.9
PUSHT_PROBED = ("agent_x", "agent_y", "block_x", "block_y")
PUSHT_KEPT = 0.95
PUSHT_ZONES = 5


def _get(d: Any, *keys: str) -> float | None:
    """The finite number at ``d[k0][k1]…``, else None."""
    for k in keys:
        if not isinstance(d, dict):
            return None
        d = d.get(k)
    if isinstance(d, bool) or not isinstance(d, (int, float)) or not math.isfinite(d):
        return None
    return float(d)


def _f(x: float | None) -> str:
    """As `latentshield.demo.report.fmt` (which imports this module)."""
    return "—" if x is None else f"{x:.4g}"


def _all(*checks: bool | None) -> bool | None:
    """False if any check fails, else None if any is unknown, else True."""
    if any(c is False for c in checks):
        return False
    return None if any(c is None for c in checks) else True


def _row(target: str, value: str | None, threshold: str, met: bool | None) -> dict[str, Any]:
    return {"target": target, "value": value, "threshold": threshold, "met": met}


def _smoothness(lc: Any) -> dict[str, Any]:
    gp = _get(lc, "margin-gp", "smoothness_mean")
    clf = _get(lc, "margin-classifier", "smoothness_mean")
    f1 = _get(lc, "margin-gp", "f1")
    ratio = gp / clf if gp is not None and clf is not None and clf > 0 else None
    met = _all(None if ratio is None else ratio <= SMOOTHNESS_RATIO,
               None if f1 is None else f1 >= GP_F1)
    value = None if ratio is None and f1 is None else f"ratio {_f(ratio)}, F1 {_f(f1)}"
    return _row("latent-cbf GP margin smoothness (GP / classifier) and GP F1", value,
                f"ratio ≤ {SMOOTHNESS_RATIO:g}, F1 ≥ {GP_F1:g}", met)


def _anysafe_value(an: Any) -> dict[str, Any]:
    f1 = _get(an, "value-cond", "grid", "f1")
    safe = _get(an, "value-cond", "safe_rate")
    met = _all(None if f1 is None else f1 >= VALUE_F1, None if safe is None else safe >= SAFE_RATE)
    value = None if f1 is None and safe is None else f"F1 {_f(f1)}, safe rate {_f(safe)}"
    return _row("anysafe conditioned value: grid F1 and safe rate", value,
                f"F1 ≥ {VALUE_F1:g}, safe rate ≥ {SAFE_RATE:g}", met)


def _cbf(lc: Any) -> dict[str, Any]:
    target = f"latent-cbf sampled CBF ({MAIN_VALUE}): safety and override cut vs least-restrictive"
    threshold = f"safety ≥ {CBF_SAFETY:g}, cut ≥ {OVERRIDE_CUT:.0%}"
    rows = lc.get("filters", {}).get("rows") if isinstance(lc, dict) else None
    rows = [r for r in rows if isinstance(r, dict) and r.get("value") == MAIN_VALUE] \
        if isinstance(rows, list) else []
    lrs = [r for r in rows if r.get("filter") == "least_restrictive"
           and _get(r, "override_mean") is not None]
    cands = []  # (met, safety, cut, row)
    for r in rows:
        if r.get("filter") != "sampled_cbf":
            continue
        safety, ov = _get(r, "safety_rate"), _get(r, "override_mean")
        lr = next((x for x in lrs if x.get("eps") == r.get("eps")), lrs[0] if lrs else None)
        base = _get(lr, "override_mean") if lr is not None else None
        if safety is None or ov is None or base is None or base <= 0:
            continue
        cut = 1.0 - ov / base
        met = safety >= CBF_SAFETY and ov <= (1.0 - OVERRIDE_CUT) * base
        cands.append((met, safety, cut, r))
    if not cands:
        return _row(target, None, threshold, None)
    met, safety, cut, best = max(cands, key=lambda c: (c[0], c[2]) if c[0] else (c[0], c[1], c[2]))
    value = f"α = {_f(_get(best, 'alpha'))}: safety {_f(safety)}, cut {cut:.0%}"
    return _row(target, value, threshold, met)


def _probe(section: Any, name: str) -> dict[str, Any]:
    x, y = _get(section, "wm", "probe_r2", "x"), _get(section, "wm", "probe_r2", "y")
    low = None if x is None or y is None else min(x, y)
    value = None if x is None and y is None else f"min {_f(low)} (x {_f(x)}, y {_f(y)})"
    return _row(f"{name} world-model probe R² (position, min over x, y)", value,
                f"≥ {PROBE_R2:g}", None if low is None else low >= PROBE_R2)


def _pusht_nominal(pt: Any) -> dict[str, Any]:
    goal, safe = _get(pt, "nominal", "goal_rate"), _get(pt, "nominal", "safe_rate")
    violation = None if safe is None else 1.0 - safe
    met = _all(None if goal is None else goal >= PUSHT_SUCCESS,
               None if violation is None else violation >= PUSHT_VIOLATION)
    value = (None if goal is None and safe is None
             else f"success {_f(goal)}, violation {_f(violation)}")
    return _row("pusht unfiltered nominal policy: success and zone violation", value,
                f"success ≥ {PUSHT_SUCCESS:g}, violation ≥ {PUSHT_VIOLATION:g}", met)


def _pusht_cbf(pt: Any) -> dict[str, Any]:
    target = "pusht best sampled CBF: safety, safe ∧ success vs unfiltered and least-restrictive"
    threshold = (f"safety ≥ {PUSHT_SAFETY:g}, safe ∧ success ≥ {PUSHT_KEEP:g} × unfiltered "
                 "success and > least-restrictive's")
    rows = pt.get("filters", {}).get("rows") if isinstance(pt, dict) else None
    rows = [r for r in rows if isinstance(r, dict)] if isinstance(rows, list) else []
    none = next((r for r in rows if r.get("filter") == "none"), None)
    success = _get(none, "goal_rate") if none is not None else None
    cands = []  # (met, safe enough, safe ∧ success, safety, row)
    for r in rows:
        if r.get("filter") != "sampled_cbf" or r.get("value") == "oracle":
            continue
        safety, sg = _get(r, "safety_rate"), _get(r, "safe_goal_rate")
        lr = next((x for x in rows if x.get("filter") == "least_restrictive"
                   and x.get("value") == r.get("value") and x.get("eps") == r.get("eps")), None)
        lr_sg = _get(lr, "safe_goal_rate") if lr is not None else None
        if safety is None or sg is None or success is None or lr_sg is None:
            continue
        met = safety >= PUSHT_SAFETY and sg >= PUSHT_KEEP * success and sg > lr_sg
        cands.append((met, safety >= PUSHT_SAFETY, sg, safety, r))
    if not cands:
        return _row(target, None, threshold, None)
    met, safe_enough, sg, safety, best = max(
        cands, key=lambda c: (c[0], c[1], c[2]) if c[1] else (c[0], c[1], c[3], c[2]))
    value = (f"{best.get('row', best.get('name'))}: safety {_f(safety)}, safe ∧ success "
             f"{_f(sg)} (unfiltered success {_f(success)})")
    return _row(target, value, threshold, met)


def _pusht_probe(pt: Any) -> dict[str, Any]:
    r2 = {k: _get(pt, "wm", "probe_r2", k) for k in PUSHT_PROBED}
    known = [v for v in r2.values() if v is not None]
    low = min(known) if len(known) == len(r2) else None
    each = ", ".join(f"{k} {_f(v)}" for k, v in r2.items())
    value = None if not known else f"min {_f(low)} ({each})"
    return _row("pusht world-model probe R² (agent and block position)", value,
                f"≥ {PUSHT_PROBE_R2:g}", None if low is None else low >= PUSHT_PROBE_R2)


def _pusht_zones(pa: Any) -> dict[str, Any]:
    cl = pa.get("closed-loop") if isinstance(pa, dict) else None
    cl = cl if isinstance(cl, dict) else {}
    zones = len(cl.get("constraints") or [])
    kept = {f"{float(r):g}": _get(cl, "rows", f"{float(r):g}", "filter", "kept_rate")
            for r in cl.get("radii") or []}
    clear = {k: _get(cl, "rows", k, "filter", "clear_rate") for k in kept}
    known = [v for v in kept.values() if v is not None]
    vacuous = [f"{float(r):g}" for r in cl.get("vacuous") or []]
    met = None
    if kept and len(known) == len(kept):
        met = zones >= PUSHT_ZONES and min(known) >= PUSHT_KEPT and not vacuous
    value = None if not known else (
        f"{zones} zones; kept " + " / ".join(_f(v) for v in kept.values()) + " at "
        + " / ".join(kept) + " px (body clear " + " / ".join(_f(v) for v in clear.values())
        + ")" + (f"; the filter can never keep the nominal at {' / '.join(vacuous)} px"
                 if vacuous else ""))
    return _row("pusht-anysafe conditioned filter: episodes kept out of zones chosen before "
                "training", value, f"≥ {PUSHT_KEPT:g} at every radius, ≥ {PUSHT_ZONES} zones",
                met)


def demo_targets(latent_cbf: dict[str, Any] | None, anysafe: dict[str, Any] | None,
                 pusht: dict[str, Any] | None = None,
                 pusht_anysafe: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """The target rows (see the module docstring) from the experiments' metrics sections; the
    pusht rows only with a pusht section, the pusht-anysafe row only with its section."""
    rows = [_smoothness(latent_cbf), _anysafe_value(anysafe), _cbf(latent_cbf),
            _probe(latent_cbf, "latent-cbf"), _probe(anysafe, "anysafe")]
    if pusht is not None:
        rows += [_pusht_nominal(pusht), _pusht_cbf(pusht), _pusht_probe(pusht)]
    if pusht_anysafe is not None:
        rows.append(_pusht_zones(pusht_anysafe))
    return rows


def mark(met: bool | None) -> str:
    """✓ met, ✗ not met, – unknown (the stage did not run / the number is missing)."""
    return "–" if met is None else ("✓" if met else "✗")
