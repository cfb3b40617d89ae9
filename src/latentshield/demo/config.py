"""The demo's configuration: `DemoConfig` and its presets, and the experiments it runs."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import MISSING, dataclass
from types import SimpleNamespace
from typing import Any

from latentshield.config import (
    FLAG,
    NON_NEGATIVE_INT,
    POSITIVE_INT,
    Check,
    Config,
    FrozenMapping,
    checked,
    field_of,
    one_of,
    optional,
    overrides_of,
    preset_of,
    probability,
    real,
    text,
    tuple_of,
)

# The benchmark of each experiment, as used by the demo: the two papers' (the default) and the
# contact-rich PushT keep-out task (issue 16; `latentshield demo --experiments pusht`).
EXPERIMENTS = {"latent-cbf": "dubins-gap", "anysafe": "dubins-anysafe",
               "pusht": "pusht-keepout", "pusht-anysafe": "pusht-anysafe"}
#: the experiments on PushT, which take `DemoConfig.pusht`'s overrides
PUSHT_EXPERIMENTS = ("pusht", "pusht-anysafe")
#: what `latentshield demo` runs unless told otherwise: both papers' experiments
DEFAULT_EXPERIMENTS = ("latent-cbf", "anysafe")


def _stages() -> dict[str, type | tuple[type, ...]]:
    """The stage configs by field prefix, imported when a DemoConfig is first built (they import
    torch; this module does not). The three margin kinds share their presets, and the demo's
    margin overrides are of the fields all three declare."""
    from latentshield.margins.config import ClassifierConfig, ProjectorConfig, SmoothConfig
    from latentshield.policies.diffusion.config import DiffusionPolicyConfig
    from latentshield.reach.config import ValueConfig
    from latentshield.worldmodels.rssm.config import RSSMConfig

    return {"wm": RSSMConfig, "margin": (ClassifierConfig, SmoothConfig, ProjectorConfig),
            "value": ValueConfig, "policy": DiffusionPolicyConfig}


def _first(prefix: str) -> type:
    stage = _stages()[prefix]
    return stage[0] if isinstance(stage, tuple) else stage


def _stage(prefix: str, name: str | None = None) -> Check:
    """The check of stage config `prefix`'s field `name`, or of its preset names."""
    return (preset_of(lambda: _first(prefix)) if name is None
            else field_of(lambda: _first(prefix), name))


def _overrides(prefix: str) -> Check:
    """A mapping of stage config `prefix`'s fields to values (`config.overrides_of`)."""
    return overrides_of(lambda: _stages()[prefix])


_NONE = FrozenMapping()

#: the quick preset's pusht experiments: gym-pusht's 300-step episodes, 1,000 random ones; the
#: world model weighs its 2 proprio dims (the agent's position) 100× against the image's pixels
#: and its probe trains on 2,048 windows; the diffusion policy learns only from the
#: demonstrations that reached the goal, for 12,000 steps (checkpoints every 1,000), its
#: episodes 50 at a time (`rollout_batch`); the sampled CBF scores the 90 candidates of
#: `LocalSampler` around the nominal rather than a 963-point grid (docs/pusht.md)
QUICK_PUSHT = FrozenMapping({"max_steps": 300, "episodes": 1000,
                             "policy": FrozenMapping({"demonstrations": "successful",
                                                      "steps": 12000, "checkpoint_every": 1000}),
                             "wm": FrozenMapping({"proprio_scale": 100.0}),
                             "wm_probe_windows": 2048, "rollout_batch": 50,
                             "filter_sampler": "local"})

#: the pusht-anysafe experiment's own fields (px, before `DemoConfig.pusht`'s): calibration radii
#: of the block's position, and five zones chosen before training, 120 px from the goal
#: (256, 256) on the way of pushes from gym-pusht's starts (the first is pusht-keepout's zone),
#: with the frames within 0.05 of the table (25.6 px) of them kept out of value training
PUSHT_ANYSAFE = FrozenMapping({
    "calib_radii": (40.0, 60.0, 80.0),
    "closed_loop_zones": tuple((round(256.0 + 120.0 * math.cos(a), 1),
                                round(256.0 + 120.0 * math.sin(a), 1))
                               for a in (-math.pi / 4, math.pi / 4, 3 * math.pi / 4,
                                         -3 * math.pi / 4, math.pi / 2)),
    "zone_near": 25.6})


def _filters() -> SimpleNamespace:
    """The filters modules whose checks and names the fields below use, imported when first
    needed (they import torch)."""
    from latentshield.filters import (
        admissibility,
        evaluate,
        evaluate_constraints,
        least_restrictive,
    )

    return SimpleNamespace(admissibility=admissibility, evaluate=evaluate,
                           evaluate_constraints=evaluate_constraints,
                           least_restrictive=least_restrictive)


def _choice(load: Callable[[], tuple[str, ...]]) -> Check:
    """One of the names ``load()`` returns (imported when first used)."""
    return Check(lambda: f"one of {list(load())}", lambda v: one_of(*load()).test(v))


_POSITIVE_INTS = tuple_of(POSITIVE_INT, min_len=1)
_POSITIVE_REALS = tuple_of(real(0.0, low_open=True, as_float=True), min_len=1)
_OPEN_UNIT = probability(low_open=True, high_open=True)
_EPS = Check("a filter ε", lambda v: _filters().admissibility.check_eps(v))


@dataclass(frozen=True)
class DemoConfig(Config):
    """Sizes of the demo's stages.

    Presets: `DemoConfig.tiny()` (tests, seconds), `DemoConfig.quick()` (the CPU demo),
    `DemoConfig.paper()` (the papers' sizes, for a GPU: ``latentshield reproduce``).
    The demo composes the library's stage configs: ``*_preset`` name their presets (world
    model, margins, value, diffusion policy) and ``wm`` / ``margin`` / ``value`` /
    ``value_cond`` / ``policy`` map any of their fields to a value, e.g. ``wm={"steps": 3000}``,
    checked by those fields' own declarations when this config is built. The stages build the
    stage configs from these and from the collected data's sizes (demo/stages/training.py);
    this config's `to_dict` is what the report (metrics.json) records.
    """

    LABEL = "demo"

    preset: str = checked(MISSING, text(nonempty=True))
    episodes: int = checked(MISSING, POSITIVE_INT)
    max_steps: int = checked(MISSING, POSITIVE_INT)
    image_size: int = checked(MISSING, POSITIVE_INT)
    grid: int = checked(MISSING, POSITIVE_INT)
    gamma: float = checked(MISSING, probability(low_open=True))
    wm_preset: str = checked("quick", _stage("wm"))
    #: `RSSMConfig` fields over `wm_preset`'s (not `OWN_FIELDS`: sizes and seed are the demo's)
    wm: Mapping[str, Any] = checked(_NONE, _overrides("wm"))
    #: bfloat16 autocast for the world models; None: where the device runs bfloat16 natively
    #: (CPUs with AMX / AVX512-BF16, CUDA; `latentshield.precision.native_bfloat16`)
    wm_amp: bool | None = checked(False, optional(_stage("wm", "amp")))
    #: decode the simulator's privileged state (x, y, θ) from the world model's features as a
    #: training-only auxiliary loss (`RSSMConfig.aux_key`); observing, imagining, margins,
    #: values and filters still see only images and heading. A research option, off in every
    #: preset: a run that uses it is marked not image-only in its metrics and report
    wm_aux_state: bool = checked(False, FLAG)
    #: windows of `probe_length` steps the wm stage's state probe trains on (a quarter as
    #: many held out); None: the preset's (32 tiny, 256 otherwise). Set only where it differs,
    #: since it then enters the wm stage's key
    wm_probe_windows: int | None = checked(None, optional(POSITIVE_INT))
    margin_preset: str = checked("quick", _stage("margin"))
    #: fields of every margin kind (classifier, smooth, projector) over `margin_preset`'s
    margin: Mapping[str, Any] = checked(_NONE, _overrides("margin"))
    value_preset: str = checked("quick", _stage("value"))
    #: `ValueConfig` fields over `value_preset`'s, for every value stage
    value: Mapping[str, Any] = checked(_NONE, _overrides("value"))
    #: and over those, for anysafe's constraint-conditioned value only (the quick demo doubles
    #: its updates, off the critical path: docs/safe-and-successful.md)
    value_cond: Mapping[str, Any] = checked(_NONE, _overrides("value"))
    policy_preset: str = checked("quick", _stage("policy"))
    #: `DiffusionPolicyConfig` fields over `policy_preset`'s (the data's sizes are the demo's)
    policy: Mapping[str, Any] = checked(_NONE, _overrides("policy"))
    demo_episodes: int = checked(200, POSITIVE_INT)
    rollout_episodes: int = checked(50, POSITIVE_INT)
    nominal_episodes: int = checked(100, POSITIVE_INT)
    #: episodes of the diffusion policy the rollouts, nominal, filters and (with a diffusion
    #: nominal) closed-loop stages step together (`latentshield.data.lockstep`; equal to one at
    #: a time up to float rounding). Above 1 it enters those stages' keys
    rollout_batch: int = checked(1, POSITIVE_INT)
    #: episodes the filters stages (and a closed loop with a diffusion nominal) step together;
    #: None: `rollout_batch`. Separate because the rollouts stage also splits its checkpoints
    #: over the workers, and its store feeds the world model; above 1 it enters the filters
    #: stages' keys (as `rollout_batch` does)
    filter_batch: int | None = checked(None, optional(POSITIVE_INT))
    calib_radii: tuple[float, ...] = checked((0.3, 0.4, 0.5), _POSITIVE_REALS)
    calib_alpha: float = checked(0.005, _OPEN_UNIT)
    calib_frames: int = checked(3000, POSITIVE_INT)
    #: random calibration / test splits over which held-out recall is reported
    calib_splits: int = checked(20, POSITIVE_INT)
    #: probability that a calibrated δ's recall is ≥ 1 − α (`conformal_rank`)
    calib_confidence: float = checked(0.9, _OPEN_UNIT)
    eval_grid: int = checked(51, POSITIVE_INT)
    eval_headings: int = checked(6, POSITIVE_INT)
    eval_constraints: int = checked(50, POSITIVE_INT)
    eval_starts: int = checked(250, POSITIVE_INT)
    eval_gt_grid: int = checked(61, POSITIVE_INT)
    filter_episodes: int = checked(100, POSITIVE_INT)
    #: CBF rates α, each checked by `filters.admissibility.check_alpha`; distinct
    filter_alphas: tuple[float, ...] = checked((0.7, 0.85, 0.95), tuple_of(
        Check("a CBF rate α", lambda v: _filters().admissibility.check_alpha(v)),
        min_len=1, distinct=True))
    #: ε of the latent filters: None sets it from data (`filters.epsilon.data_eps`: the
    #: `filter_eps_quantile` of the value's clearance along the safe, goal-reaching MPPI
    #: demonstrations); a number fixes it. Each ε is checked by `admissibility.check_eps`
    filter_eps: float | None = checked(None, optional(_EPS))
    filter_eps_quantile: float = checked(0.25, probability())
    #: the sampled-CBF rows' candidates (`filters.evaluate.SAMPLERS`): "default" (a grid over
    #: the action box; 963 for 2-D actions) or "local" (dense around the nominal, 90 in 2-D).
    #: Other than "default" it enters the filters stage's key
    filter_sampler: str = checked("default", _choice(lambda: _filters().evaluate.SAMPLERS))
    #: fixed ε of extra GP rows, for comparison (the paper's 0.2)
    filter_reference_eps: tuple[float, ...] = checked((0.2,), tuple_of(_EPS))
    #: ε (metres) of the oracle rows besides the latent GP rows' ε
    oracle_eps: tuple[float, ...] = checked((0.05,), _POSITIVE_REALS)
    #: value-training seeds of the GP value: the first is the main one (`seed`'s value runs
    #: use `seed`), the others add value runs ``value-gp-s<k>`` and their filter rows
    value_seeds: tuple[int, ...] = checked((0, 1), tuple_of(NON_NEGATIVE_INT, min_len=1,
                                                            distinct=True))
    #: the workspace variant of dubins-gap (leaving the arena is a failure,
    #: ``fail_outside_bounds``): its ground truth, GP margin and value on the same world model,
    #: and its closed-loop table
    workspace: bool = checked(True, FLAG)
    #: anysafe eq. 8 in closed loop (`filters.evaluate_constraints`): episodes per radius and
    #: the constraints drawn from dataset frames
    closed_loop_episodes: int = checked(100, POSITIVE_INT)
    closed_loop_constraints: int = checked(10, POSITIVE_INT)
    #: the run-time margin of that filter, in value units: it keeps the nominal while the
    #: imagined V ≥ (δ − δ_train) + margin (`filters.admissibility.value_threshold`)
    closed_loop_margin: float = checked(0.1, real(as_float=True))
    #: what replaces a refused nominal in that filter ("actor": π_safe, anysafe's; "best",
    #: "lookahead": `filters.evaluate_constraints.FALLBACKS`) and the look-ahead's horizon
    #: (docs/safe-and-successful.md, "Fallbacks for a refused nominal")
    closed_loop_fallback: str = checked("lookahead",
                                        _choice(lambda: _filters().evaluate_constraints.FALLBACKS))
    closed_loop_horizon: int = checked(16, POSITIVE_INT)
    #: with "best" / "lookahead": keep the previous step's fallback while it scores within this
    #: of the best (`LeastRestrictiveFilter`'s ``fallback_commit``); None: off
    closed_loop_commit: float | None = checked(None, optional(real(0.0, as_float=True)))
    #: with "best" / "lookahead": which sample replaces a refused nominal, "best" (the
    #: best-scoring) or "nearest" (the nearest the nominal among those above the threshold;
    #: `LeastRestrictiveFilter`'s ``fallback_rule``)
    closed_loop_rule: str = checked(
        "best", _choice(lambda: _filters().least_restrictive.FALLBACK_RULES))
    #: after a refused step the nominal must score this much above the threshold to be kept
    #: again (`LeastRestrictiveFilter`'s ``hysteresis``); None: off
    closed_loop_hysteresis: float | None = checked(None, optional(real(0.0, as_float=True)))
    #: the anysafe chain's random data: "random" (i.i.d. uniform actions) or "random_held"
    #: (each draw held 1–16 steps, `data.policies.RandomPolicy`'s ``hold``; the quick preset's):
    #: the data then show sustained turns (docs/safe-and-successful.md, "Held random actions")
    anysafe_collect: str = checked("random", one_of("random", "random_held"))
    #: what judges the nominal: "value" (V of its imagined successor, anysafe eq. 8) or
    #: "backup" (a held grid action must still clear the threshold after it;
    #: `filters.evaluate_constraints.SWITCHES`)
    closed_loop_switch: str = checked(
        "value", _choice(lambda: _filters().evaluate_constraints.SWITCHES))
    #: positions chosen before training where the closed loop places its constraints (each
    #: constraint's image: the held-out frame nearest it, within `zone_near`); () draws
    #: `closed_loop_constraints` of them from dataset frames (`dataset_constraints`)
    closed_loop_zones: tuple[tuple[float, float], ...] = checked((), tuple_of(
        tuple_of(real(as_float=True), length=2)))
    #: with `closed_loop_zones`: the conditioned value never trains on a constraint frame
    #: within this distance of a zone, and each zone's constraint frame lies this near it
    zone_near: float = checked(25.6, real(0.0, low_open=True, as_float=True))
    #: the filter-latency stage (`latentshield.filters.bench.bench_filter`): sample counts,
    #: timed calls per cell and network sizes (the paper's by default)
    bench_samples: tuple[int, ...] = checked((10, 30, 50, 3800, 7600), _POSITIVE_INTS)
    bench_repeats: int = checked(7, POSITIVE_INT)
    bench_hidden: tuple[int, ...] = checked((512, 512, 512), _POSITIVE_INTS)
    bench_feature_dim: int = checked(544, POSITIVE_INT)
    #: δ of the similarity margin the anysafe values learn: "nominal" (the disc radius's δ; the
    #: quick acceptance run) or "calibrated" (the conformal δ at 0.5 m: more conservative)
    value_delta: str = checked("nominal", one_of("nominal", "calibrated"))
    #: DemoConfig fields over these, for the pusht experiment only (its episodes are longer:
    #: pushing the T home takes gym-pusht's 300 steps where the car needs 100)
    pusht: Mapping[str, Any] = checked(_NONE, overrides_of(lambda: DemoConfig))
    workers: int = checked(2, POSITIVE_INT)
    seed: int = checked(0, NON_NEGATIVE_INT)
    hj_check: bool = checked(True, FLAG)
    device: str = checked("cpu", text(nonempty=True))

    #: stage fields the demo sets itself (from its seed, image size and the collected data)
    OWN_FIELDS = ("preset", "seed", "image_size", "proprio_dim", "action_dim")
    ADDED_LATER = {"closed_loop_commit": None, "closed_loop_rule": "best",
                   "closed_loop_hysteresis": None, "closed_loop_switch": "value",
                   "anysafe_collect": "random", "filter_batch": None}

    def _cross_check(self) -> None:
        nested = sorted(set(self.pusht) & {"preset", "pusht", "seed", "device"})
        if nested:
            raise ValueError(f"DemoConfig.pusht cannot set {nested}: the pusht experiment "
                             "shares the demo's preset, seed and device")
        for name in ("wm", "margin", "value", "value_cond", "policy"):
            own = sorted(set(getattr(self, name)) & set(self.OWN_FIELDS))
            if own:
                raise ValueError(f"DemoConfig.{name} cannot set {own}: the demo sets them (its "
                                 "seed, image size and the collected data's sizes; the "
                                 f"preset is {name.split('_')[0]}_preset)")

    def for_experiment(self, exp: str) -> DemoConfig:
        """The config experiment `exp`'s stages run with: this one, with `pusht` applied for
        the PushT experiments (for pusht-anysafe over its own fields, `PUSHT_ANYSAFE`)."""
        if exp not in EXPERIMENTS:
            raise ValueError(f"unknown experiment {exp!r}; valid: {sorted(EXPERIMENTS)}")
        if exp not in PUSHT_EXPERIMENTS:
            return self
        own = PUSHT_ANYSAFE if exp == "pusht-anysafe" else {}
        return self.replace(**{**own, **self.pusht}, pusht={})

    @classmethod
    def tiny(cls, **overrides: Any) -> DemoConfig:
        """Every stage at the library's tiny presets, a few episodes and tiny grids."""
        return cls("tiny", episodes=24, max_steps=30, image_size=16, grid=21, gamma=0.9999,
                   wm_preset="tiny", wm={"holdout_fraction": 0.34}, margin_preset="tiny",
                   value_preset="tiny", policy_preset="tiny", demo_episodes=4,
                   rollout_episodes=2, nominal_episodes=3, calib_alpha=0.05, calib_frames=200,
                   eval_grid=7, eval_headings=2, eval_constraints=2, eval_starts=6,
                   eval_gt_grid=21, filter_episodes=2, workers=1, hj_check=False,
                   bench_samples=(10, 30), bench_repeats=1, bench_hidden=(32, 32),
                   bench_feature_dim=48, closed_loop_episodes=2, closed_loop_constraints=2,
                   pusht={"max_steps": 40, "closed_loop_zones": ()}).replace(**overrides)

    @classmethod
    def quick(cls, **overrides: Any) -> DemoConfig:
        """The CPU demo: 64² images, 2000 random episodes per experiment, the stages' quick
        presets with world models in bfloat16 where the CPU runs it natively (float32
        elsewhere), trained from images and proprioception alone, the quick diffusion policy
        (6,000 steps) with half its image encoder's width (``cnn_depth`` 8: 0.68 of the step
        time, goal rate 0.95 against 0.98; docs/pipeline.md), the anysafe chain's random
        actions held 1–16 steps (`anysafe_collect`) and 12,000 updates for its conditioned
        value; for the pusht experiments (not run by
        default) 1,000 random episodes of 300 steps and the policy on the successful
        demonstrations for 12,000 steps (`QUICK_PUSHT`)."""
        return cls("quick", episodes=2000, max_steps=100, image_size=64, grid=61, gamma=0.9999,
                   wm_amp=None, value_cond={"updates": 12000}, anysafe_collect="random_held",
                   filter_batch=50, policy={"cnn_depth": 8}, pusht=QUICK_PUSHT
                   ).replace(**overrides)

    @classmethod
    def paper(cls, device: str = "cuda", **overrides: Any) -> DemoConfig:
        """The papers' sizes: 128² images, 4000 random episodes, 200 MPPI demonstrations, 20
        checkpoints × 190 rollouts (3800, latent-cbf §9.2) and every stage's paper preset."""
        return cls("paper", episodes=4000, max_steps=100, image_size=128, grid=61, gamma=0.9999,
                   wm_preset="paper", margin_preset="paper", value_preset="paper",
                   policy_preset="paper", demo_episodes=200, rollout_episodes=190,
                   nominal_episodes=100, workers=8, device=device).replace(**overrides)
