"""The closed-loop table: task success first, then safety, override and the closest approach.

Rows come from `evaluate_filters` (one metrics dict per row). A latent row is compared with the
oracle row of the same scheme (`filters.oracle`: same class, sampler and α, exact value) at the
same ε; its ``oracle_ratio`` is ``safe_goal_rate(latent) / safe_goal_rate(oracle)`` (None when
the oracle row is missing or reaches the goal safely in no episode).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from latentshield.filters.results import ORACLE, FilterRow

__all__ = ["add_oracle_ratios", "closed_loop_table", "oracle_row"]


def oracle_row(row: str, eps: float) -> str:
    """The name of the oracle counterpart of latent row `row` (a name) at ε (metres):
    ``oracle_cbf_a0.7_eps0.05`` (`FilterRow.oracle`)."""
    return FilterRow.parse(row).oracle(eps).name


def add_oracle_ratios(metrics: Mapping[str, Mapping[str, Any]], eps: float
                      ) -> dict[str, dict[str, Any]]:
    """A copy of `metrics` (row → metrics) where every latent row other than ``none`` has
    ``oracle_row`` and ``oracle_ratio`` against the oracle row of its scheme at `eps`."""
    out = {name: dict(m) for name, m in metrics.items()}
    for name, m in out.items():
        row = FilterRow.parse(name)
        if row.kind == "none" or row.value == ORACLE:
            continue
        twin = row.oracle(eps).name
        o = out.get(twin)
        m["oracle_row"] = twin if o is not None else None
        m["oracle_ratio"] = (float(m["safe_goal_rate"]) / float(o["safe_goal_rate"])
                             if o is not None and o.get("safe_goal_rate") else None)
    return out


def _num(v: Any, fmt: str = "{:.2f}") -> str:
    return "—" if v is None else fmt.format(v)


def closed_loop_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """Markdown table of closed-loop rows. Each row: ``row`` (its label), ``eps`` (None for the
    unfiltered row) and the metrics of `evaluate_filters` (optionally ``latency_ms`` and
    ``oracle_ratio``). The *vs oracle* column is there when some row has an ``oracle_ratio``
    key (a benchmark with a ground truth)."""
    oracle = any("oracle_ratio" in r for r in rows)
    lines = ["| row | ε | safe ∧ goal [95 % CI] | safety | goal | override \\|Δa\\| | "
             "interventions / step | min true margin (mean, p5) | latency ms |"
             + (" vs oracle |" if oracle else ""),
             "|---|---|---|---|---|---|---|---|---|" + ("---|" if oracle else "")]
    for r in rows:
        ci = r.get("safe_goal_ci") or [None, None]
        sg = f"{r['safe_goal_rate']:.2f} [{_num(ci[0])}, {_num(ci[1])}]"
        override = "—" if not r.get("intervention_rate") else \
            f"{r['override_mean']:.2f} ± {r['override_std']:.2f}"
        margin = f"{_num(r.get('min_margin_mean'), '{:.3f}')}, " \
                 f"{_num(r.get('min_margin_p5'), '{:.3f}')}"
        lines.append(f"| {r['row']} | {_num(r.get('eps'), '{:.3g}')} | {sg} | "
                     f"{r['safety_rate']:.2f} | {r['goal_rate']:.2f} | {override} | "
                     f"{r.get('intervention_rate', 0.0):.2f} | {margin} | "
                     f"{_num(r.get('latency_ms'), '{:.3g}')} |"
                     + (f" {_num(r.get('oracle_ratio'))} |" if oracle else ""))
    return "\n".join(lines) + "\n"
