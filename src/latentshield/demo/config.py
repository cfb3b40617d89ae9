"""The demo's configuration: `DemoConfig` and its presets, and the experiments it runs."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

# The benchmark of each paper's experiment, as used by the demo.
EXPERIMENTS = {"latent-cbf": "dubins-gap", "anysafe": "dubins-anysafe"}


@dataclass(frozen=True)
class DemoConfig:
    """Sizes of the demo's stages.

    Presets: `DemoConfig.tiny()` (tests, seconds), `DemoConfig.quick()` (the CPU demo),
    `DemoConfig.paper()` (the papers' sizes, for a GPU: ``latentshield reproduce``).
    ``*_preset`` name the presets of the library's stage configs (world model, margins, value,
    diffusion policy); ``*_steps`` / ``value_updates`` override their training lengths.
    """

    preset: str
    episodes: int
    max_steps: int
    image_size: int
    grid: int
    gamma: float
    wm_preset: str = "quick"
    wm_steps: int | None = None
    wm_holdout: float | None = None
    #: bfloat16 autocast for the world models (CPUs with AMX / AVX512-BF16, or CUDA)
    wm_amp: bool = False
    #: decode the simulator's privileged state (x, y, θ) from the world model's features as a
    #: training-only auxiliary loss (`RSSMConfig.aux_key`); observing, imagining, margins,
    #: values and filters still see only images and heading. The quick CPU schedule needs it:
    #: without it the small car is found late or never (docs/pipeline.md, "world model")
    wm_aux_state: bool = False
    margin_preset: str = "quick"
    margin_steps: int | None = None
    value_preset: str = "quick"
    value_updates: int | None = None
    policy_preset: str = "quick"
    policy_steps: int | None = None
    demo_episodes: int = 200
    rollout_episodes: int = 50
    nominal_episodes: int = 100
    calib_radii: tuple[float, ...] = (0.3, 0.4, 0.5)
    calib_alpha: float = 0.005
    calib_frames: int = 3000
    #: random calibration / test splits over which held-out recall is reported
    calib_splits: int = 20
    #: probability that a calibrated δ's recall is ≥ 1 − α (`conformal_rank`)
    calib_confidence: float = 0.9
    eval_grid: int = 51
    eval_headings: int = 6
    eval_constraints: int = 50
    eval_starts: int = 250
    eval_gt_grid: int = 61
    filter_episodes: int = 100
    filter_alphas: tuple[float, ...] = (0.7, 0.85, 0.95)
    #: ε of the latent filters: None sets it from data (`filters.epsilon.data_eps`: the
    #: `filter_eps_quantile` of the value's clearance along the safe, goal-reaching MPPI
    #: demonstrations); a number fixes it
    filter_eps: float | None = None
    filter_eps_quantile: float = 0.25
    #: fixed ε of extra GP rows, for comparison (the paper's 0.2)
    filter_reference_eps: tuple[float, ...] = (0.2,)
    #: ε (metres) of the oracle rows besides the latent GP rows' ε
    oracle_eps: tuple[float, ...] = (0.05,)
    #: value-training seeds of the GP value: the first is the main one (`seed`'s value runs
    #: use `seed`), the others add value runs ``value-gp-s<k>`` and their filter rows
    value_seeds: tuple[int, ...] = (0, 1)
    #: the workspace variant of dubins-gap (leaving the arena is a failure,
    #: ``fail_outside_bounds``): its ground truth, GP margin and value on the same world model,
    #: and its closed-loop table
    workspace: bool = True
    #: anysafe eq. 8 in closed loop (`filters.evaluate_constraints`): episodes per radius and
    #: the constraints drawn from dataset frames
    closed_loop_episodes: int = 100
    closed_loop_constraints: int = 10
    #: the filter-latency stage (`latentshield.filters.bench.bench_filter`): sample counts,
    #: timed calls per cell and network sizes (the paper's by default)
    bench_samples: tuple[int, ...] = (10, 30, 50, 3800, 7600)
    bench_repeats: int = 7
    bench_hidden: tuple[int, ...] = (512, 512, 512)
    bench_feature_dim: int = 544
    #: δ of the similarity margin the anysafe values learn: "nominal" (the disc radius's δ; the
    #: quick acceptance run) or "calibrated" (the conformal δ at 0.5 m: more conservative)
    value_delta: str = "nominal"
    workers: int = 2
    seed: int = 0
    hj_check: bool = True
    device: str = "cpu"

    def __post_init__(self) -> None:
        for name in ("episodes", "max_steps", "image_size", "grid", "workers", "demo_episodes",
                     "rollout_episodes", "nominal_episodes", "calib_frames", "eval_grid",
                     "eval_headings", "eval_constraints", "eval_starts", "eval_gt_grid",
                     "calib_splits",
                     "filter_episodes", "bench_repeats", "bench_feature_dim",
                     "closed_loop_episodes", "closed_loop_constraints"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"DemoConfig.{name} must be a positive integer, got {value!r}")
        for name in ("bench_samples", "bench_hidden"):
            values = tuple(getattr(self, name))
            if not values or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 1
                                     for v in values):
                raise ValueError(f"DemoConfig.{name} must be non-empty positive integers, got "
                                 f"{values!r}")
            object.__setattr__(self, name, values)
        for name in ("wm_steps", "margin_steps", "value_updates", "policy_steps"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int)
                                      or value < 1):
                raise ValueError(f"DemoConfig.{name} must be a positive integer or None, got "
                                 f"{value!r}")
        if self.value_delta not in ("nominal", "calibrated"):
            raise ValueError(f"DemoConfig.value_delta must be 'nominal' or 'calibrated', got "
                             f"{self.value_delta!r}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"DemoConfig.gamma must be in (0, 1], got {self.gamma!r}")
        if not 0 < self.calib_alpha < 1:
            raise ValueError(f"DemoConfig.calib_alpha must be in (0, 1), got "
                             f"{self.calib_alpha!r}")
        if self.wm_holdout is not None and not 0 < self.wm_holdout < 1:
            raise ValueError(f"DemoConfig.wm_holdout must be in (0, 1), got {self.wm_holdout!r}")
        for name in ("calib_radii", "oracle_eps"):
            values = tuple(float(v) for v in getattr(self, name))
            if not values or not all(math.isfinite(v) and v > 0 for v in values):
                raise ValueError(f"DemoConfig.{name} must be non-empty positive numbers")
            object.__setattr__(self, name, values)
        from latentshield.filters.evaluate import parse_alphas

        # [0, 1], distinct: fail here, not after hours of training
        object.__setattr__(self, "filter_alphas", parse_alphas(tuple(self.filter_alphas)))
        refs = tuple(float(v) for v in self.filter_reference_eps)
        if not all(math.isfinite(v) for v in refs):
            raise ValueError("DemoConfig.filter_reference_eps must be finite numbers")
        object.__setattr__(self, "filter_reference_eps", refs)
        if self.filter_eps is not None and (isinstance(self.filter_eps, bool) or not isinstance(
                self.filter_eps, int | float) or not math.isfinite(self.filter_eps)):
            raise ValueError(f"DemoConfig.filter_eps must be None (from data) or a finite "
                             f"number, got {self.filter_eps!r}")
        if not 0 < self.calib_confidence < 1:
            raise ValueError(f"DemoConfig.calib_confidence must be in (0, 1), got "
                             f"{self.calib_confidence!r}")
        if not 0 <= self.filter_eps_quantile <= 1:
            raise ValueError(f"DemoConfig.filter_eps_quantile must be in [0, 1], got "
                             f"{self.filter_eps_quantile!r}")
        seeds = tuple(self.value_seeds)
        if not seeds or len(set(seeds)) != len(seeds) or not all(
                isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in seeds):
            raise ValueError(f"DemoConfig.value_seeds must be distinct non-negative integers, "
                             f"got {seeds!r}")
        object.__setattr__(self, "value_seeds", seeds)

    @classmethod
    def tiny(cls) -> DemoConfig:
        """Every stage at the library's tiny presets, a few episodes and tiny grids."""
        return cls("tiny", episodes=24, max_steps=30, image_size=16, grid=21, gamma=0.9999,
                   wm_preset="tiny", wm_holdout=0.34, wm_aux_state=True, margin_preset="tiny",
                   value_preset="tiny",
                   policy_preset="tiny", policy_steps=None, demo_episodes=4,
                   rollout_episodes=2, nominal_episodes=3, calib_alpha=0.05, calib_frames=200,
                   eval_grid=7, eval_headings=2, eval_constraints=2, eval_starts=6,
                   eval_gt_grid=21, filter_episodes=2, workers=1, hj_check=False,
                   bench_samples=(10, 30), bench_repeats=1, bench_hidden=(32, 32),
                   bench_feature_dim=48, closed_loop_episodes=2, closed_loop_constraints=2)

    @classmethod
    def quick(cls) -> DemoConfig:
        """The CPU demo: 64² images, 2000 random episodes per experiment, the stages' quick
        presets with bfloat16 world models trained with the privileged state as an auxiliary
        target (`wm_aux_state`), the quick diffusion policy (6,000 steps)."""
        return cls("quick", episodes=2000, max_steps=100, image_size=64, grid=61, gamma=0.9999,
                   wm_amp=True, wm_aux_state=True)

    @classmethod
    def paper(cls, device: str = "cuda") -> DemoConfig:
        """The papers' sizes: 128² images, 4000 random episodes, 200 MPPI demonstrations, 20
        checkpoints × 190 rollouts (3800, latent-cbf §9.2) and every stage's paper preset."""
        return cls("paper", episodes=4000, max_steps=100, image_size=128, grid=61,
                   gamma=0.9999, wm_preset="paper", margin_preset="paper",
                   value_preset="paper", policy_preset="paper", policy_steps=None,
                   demo_episodes=200, rollout_episodes=190, nominal_episodes=100,
                   workers=8, device=device)

    @classmethod
    def preset_named(cls, name: str, **overrides: Any) -> DemoConfig:
        presets = {"tiny": cls.tiny, "quick": cls.quick, "paper": cls.paper}
        if name not in presets:
            raise ValueError(f"unknown demo preset {name!r}; valid presets are {sorted(presets)}")
        cfg = presets[name]()
        return dataclasses.replace(cfg, **overrides) if overrides else cfg

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(self).items()}
