"""benchmarks/wm_seeds.py: the per-seed world-model table, on a tiny store."""

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "wm_seeds.py"


def _run(store, work, *extra):
    return subprocess.run([sys.executable, str(SCRIPT), "--data", str(store), "--work",
                           str(work), "--preset", "tiny", "--every", "2", *extra],
                          capture_output=True, text=True, timeout=300)


def test_wm_seeds_table_chunks_reuse_and_refusal(gap16_store, tmp_path):
    work = tmp_path / "seeds"
    res = _run(gap16_store, work, "--seeds", "0,1")
    assert res.returncode == 0, res.stderr
    table = json.loads(res.stdout[res.stdout.index("{\n"):])
    assert table["image_only"] is True and table["escape_threshold"] == \
        0.5 * table["plateau_mse"] > 0
    assert [r["seed"] for r in table["rows"]] == [0, 1]
    for row in table["rows"]:
        assert row["aux_key"] == "" and row["steps"] == 6  # the tiny preset, image-only
        assert [step for step, _ in row["curve"]] == [2, 4, 6]  # no pre-training in tiny
        assert row["escape_step"] in (None, 2, 4, 6)
        if row["escape_step"] is not None:
            first = next(s for s, mse in row["curve"] if mse < table["escape_threshold"])
            assert row["escape_step"] == first
        assert set(row["open_loop_mse"]) == {"1", "4"}  # the tiny preset's horizons
        assert -1e9 < row["probe_r2_x"] <= 1 and row["recon_mse"] >= 0
    assert table["rows"][0]["curve"] != table["rows"][1]["curve"]  # the seed matters
    # a finished seed is read back, not trained again
    again = _run(gap16_store, work, "--seeds", "1")
    assert again.returncode == 0, again.stderr
    assert json.loads(again.stdout)["rows"] == [table["rows"][1]]
    # an unfinished one is refused
    (work / "seed1" / "seed.json").unlink()
    refused = _run(gap16_store, work, "--seeds", "1")
    assert refused.returncode != 0 and "unfinished run" in refused.stderr
