"""The stage sub-commands that have no test file of their own: render and gt."""

import json

import matplotlib.image
import numpy as np
from click.testing import CliRunner

from latentshield.cli import main


def test_render_writes_a_png_of_the_requested_size(tmp_path):
    out = tmp_path / "car.png"
    r = CliRunner().invoke(main, ["render", "--env", "dubins-gap", "--state", "-0.8,0.2,0.7",
                                  "--size", "128", "--out", str(out)])
    assert r.exit_code == 0, r.output
    img = matplotlib.image.imread(out)
    assert img.shape[:2] == (128, 128)
    bad = CliRunner().invoke(main, ["render", "--env", "dubins-gap", "--state", "0,0",
                                    "--out", str(out)])
    assert bad.exit_code != 0 and "3 finite comma-separated numbers" in bad.output
    unknown = CliRunner().invoke(main, ["render", "--env", "nope", "--state", "0,0,0",
                                        "--out", str(out)])
    assert unknown.exit_code != 0 and "valid names" in unknown.output


def test_gt_writes_value_npz_and_metrics(tmp_path):
    for gamma in ("0.99", "1"):
        out = tmp_path / f"gt{gamma}"
        r = CliRunner().invoke(main, ["gt", "--env", "dubins-anysafe", "--constraint", "0.3,-0.2",
                                      "--grid", "21", "--gamma", gamma, "--out", str(out)])
        assert r.exit_code == 0, r.output
        with np.load(out / "value.npz", allow_pickle=False) as z:
            x, y, th, V = z["x"], z["y"], z["theta"], z["V"]
        assert V.shape == (len(x), len(y), len(th)) == (21, 21, 21)
        # the failure disc moved with --constraint: the node nearest (0.3, -0.2) is unsafe
        i, j = np.abs(x - 0.3).argmin(), np.abs(y + 0.2).argmin()
        assert (V[i, j] < 0).all() and (V[0, -1] > 0).any()
        metrics = json.loads((out / "metrics.json").read_text())
        assert metrics["gamma"] == float(gamma) and metrics["residual"] < 1e-5
        assert metrics["solve_seconds"] > 0
        assert (out / "value_slices.png").exists()
