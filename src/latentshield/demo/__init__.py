"""The end-to-end demo: the whole pipeline of both papers' experiments, stage by stage.

anysafe (``dubins-anysafe``, anysafe-paper §V):

1. ``collect`` — random-action data (uniform initial states, uniform actions);
2. ``gt`` — the ground-truth discounted value function on an (x, y, θ) grid;
3. ``hj`` — the cross-check of the undiscounted solution against hj_reachability (if installed);
4. ``wm`` — the world model (RSSM), evaluated open loop on held-out episodes;
5. ``proj`` — the failure projector (similarity margin, anysafe eq. 3–4);
6. ``calibrate`` — conformal thresholds δ at radii 0.3 / 0.4 / 0.5 m (anysafe Table III);
7. ``value-cond`` — the constraint-conditioned value (anysafe eq. 7), against ground truth;
8. ``value-fixed`` — the same with one fixed constraint at (0, 0).

latent-cbf (``dubins-gap``, latent-cbf-paper §6.1, §9.2):

1. ``collect``, 2. ``gt`` — as above;
3. ``demos`` — MPPI demonstrations from the demonstrator's start box;
4. ``policy`` — the diffusion nominal policy trained on them;
5. ``rollouts`` — its intermediate checkpoints rolled out from out-of-distribution starts;
6. ``merge`` — random + demonstrations + rollouts in one store;
7. ``wm`` — the world model on the merged store;
8. ``nominal`` — unfiltered nominal-policy rollouts (the margins' and filters' test episodes);
9. ``margin-classifier`` / ``margin-gp`` — the NoGP and GP margins;
10. ``value-nogp`` / ``value-gp`` — values learned with nominal-policy mixing, against ground
    truth;
11. ``filters`` — closed-loop filtering of the nominal policy (none, least restrictive, sampled
    CBF at several α), skipped with a record when the filter evaluation is not available.

Each stage is cached under a content hash of its parameters and of its upstream stages' keys
(`cached_stage`): a re-run skips finished stages, a change upstream re-runs everything below it,
and a killed run resumes at the stage it stopped in (training stages continue from their last
checkpoint when the interrupted attempt had the same key).

The report folder gets ``report.md``, ``metrics.json`` (stage metrics under ``latent_cbf`` and
``anysafe``) and PNG figures (and a GIF when the filters stage makes one). Work products go
under ``work/<experiment>/<stage>``. See docs/pipeline.md.

The package, one concern a module: `config` (`DemoConfig`, `EXPERIMENTS`), `cache` (the stage
cache), `stages` (the stage closures: `stages.data`, `stages.training`, `stages.filters`),
`pipeline` (one experiment's key chain), `experiments` (the two papers' stage chains),
`parallel` (experiments side by side in spawned processes), `runner` (`run_demo`), `figures`,
`reference` (the papers' numbers) and `report` (``report.md``).
"""

from latentshield.demo.cache import ATTEMPT_FILE, STAGE_FILE, cached_stage, resume_attempt
from latentshield.demo.config import DEFAULT_EXPERIMENTS, EXPERIMENTS, DemoConfig
from latentshield.demo.pipeline import Progress
from latentshield.demo.reference import (
    PAPER_CALIBRATION,
    PAPER_FILTERS,
    PAPER_MARGINS,
    PAPER_VALUES,
)
from latentshield.demo.runner import run_demo
from latentshield.demo.stages.filters import BENCH_FILE, FILTERS_MISSING

__all__ = ["ATTEMPT_FILE", "BENCH_FILE", "DEFAULT_EXPERIMENTS", "EXPERIMENTS", "FILTERS_MISSING",
           "PAPER_CALIBRATION", "PAPER_FILTERS", "PAPER_MARGINS", "PAPER_VALUES", "STAGE_FILE",
           "DemoConfig", "Progress", "cached_stage", "resume_attempt", "run_demo"]
