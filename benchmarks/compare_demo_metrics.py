"""Compare two demo `metrics.json` files, timings aside (issue 15's "identical output" check).

    python benchmarks/compare_demo_metrics.py BASE/metrics.json NEW/metrics.json \
        [--roots BASE_WORK NEW_WORK]

Prints JSON: ``{"identical": bool, "compared": n leaves, "differences": [{path, base, new}]}``
(at most 50 differences listed) and exits 1 when they differ. Ignored: every key that is a
timing (``*seconds*``, ``*_ms``, ``latency*``, ``*_per_s*``), the ``filter_speed`` section (a
latency benchmark) and the top-level ``version``. With ``--roots``, paths under BASE_WORK (as
written, or absolute) in the base file are read as the same paths under NEW_WORK, and run
digests (``*digest``, which hash configs that record those paths) are not compared. Floats must
be equal exactly: a refactor that keeps behaviour keeps every bit.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

IGNORED_SECTIONS = {"filter_speed"}


def ignored(key: str) -> bool:
    k = key.lower()
    return "seconds" in k or k.endswith("_ms") or k.startswith("latency") or "_per_s" in k


ROOTS: list[tuple[str, str]] = []


def relocate(value: Any) -> Any:
    if isinstance(value, str):
        for old, new in ROOTS:
            value = value.replace(old, new)
    return value


def compare(base: Any, new: Any, path: str, out: list[dict[str, Any]]) -> int:
    """Append differences between `base` and `new` under `path`; returns the leaves compared."""
    if isinstance(base, dict) and isinstance(new, dict):
        n = 0
        for key in sorted(set(base) | set(new)):
            if ignored(key) or (path == "" and key in IGNORED_SECTIONS | {"version"}) or (
                    ROOTS and key.endswith("digest")):
                continue
            if key not in base or key not in new:
                out.append({"path": f"{path}/{key}", "base": base.get(key, "<missing>"),
                            "new": new.get(key, "<missing>")})
                continue
            n += compare(base[key], new[key], f"{path}/{key}", out)
        return n
    if isinstance(base, list) and isinstance(new, list):
        if len(base) != len(new):
            out.append({"path": path, "base": f"{len(base)} items", "new": f"{len(new)} items"})
            return 1
        return sum(compare(b, c, f"{path}[{i}]", out) for i, (b, c)
                   in enumerate(zip(base, new, strict=True)))
    base = relocate(base)
    if base != new or type(base) is not type(new):
        out.append({"path": path, "base": base, "new": new})
    return 1


def main(argv: list[str]) -> int:
    if len(argv) == 5 and argv[2] == "--roots":
        old, new = argv[3].rstrip("/"), argv[4].rstrip("/")
        ROOTS.extend([(str(Path(old).resolve()), str(Path(new).resolve())), (old, new)])
        argv = argv[:2]
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    base, new = (json.loads(Path(a).read_text()) for a in argv)
    diffs: list[dict[str, Any]] = []
    n = compare(base, new, "", diffs)
    print(json.dumps({"identical": not diffs, "compared": n, "differences": diffs[:50],
                      "n_differences": len(diffs)}, indent=1, default=str))
    return 0 if not diffs else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
