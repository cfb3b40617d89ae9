"""Closed-loop evaluation of safety filters on the true simulator.

`evaluate_filters` runs, for every filter, the same `episodes` episodes of a benchmark: episode
i starts from the env seed and nominal-policy seed ``episode_seeds(seed, i)`` of
`latentshield.data.collect` (the seeds `collect` and ``eval-policy`` use, so the ``none`` row
reproduces an unfiltered ``eval-policy`` run with the same seed, start box and step limit). Each
step the nominal policy acts on the observation (``policy.act(obs, info)`` for a privileged
policy such as MPPI), the filter turns that nominal into the executed action, and the env steps
with the executed action. Every filter row therefore sees the same starts, goals and nominal
random streams, and rows are comparable episode by episode (until their trajectories diverge).

Definitions (per episode, the same as `latentshield.policies.diffusion.rollout_metrics`):

* safe: the state never entered the failure set, the initial state included;
* goal reached: the episode terminated at the goal (``termination == "goal_reached"``);
* stalled: the episode ran to the step limit (truncated) without ever failing — it neither
  reached the goal nor failed (on a benchmark without a goal every safe, full-length episode
  is stalled);
* an intervention: a step whose executed action differs from the nominal action
  (`FilterInfo.intervened`); its override |Δa| = ‖a_exec − a_nom‖₂ in physical units, i.e. the
  normalised difference times the benchmark's ``action_scale(spec)`` (``spec.max_turn_rate``
  rad/s for the Dubins car);
* latency: `FilterInfo.latency_ms`, wall time of one filter call (posterior update included).

Metrics per filter row, task success first: ``safe_goal_rate`` (safe and at the goal) with
``safe_goal_ci``, its Wilson 95 % interval; then ``safety_rate``, ``goal_rate``,
``min_margin_mean`` / ``min_margin_p5`` (the mean and 5th percentile over episodes of the
episode's minimum true margin ``info["margin"]``, metres for the Dubins car; None when the
benchmark's margin is infinite), ``stall_rate``,
``out_of_bounds_rate`` (fractions of episodes); ``mean_steps``; ``override_mean`` /
``override_std`` (rad/s, over intervened steps only; 0.0 / 0.0 when the filter never
intervened); ``interventions`` (mean intervened steps per episode); ``intervention_rate``
(intervened steps / all steps); ``fallback_rate`` (steps where the safety policy's action was
executed because the nominal, or every sample, failed the filter's test); ``latency_ms`` /
``latency_p95_ms`` (median / 95th percentile per-step filter latency, milliseconds);
``episodes``.

`standard_filters` builds the usual rows from a value run: ``none``; ``lr`` (least-restrictive,
Q(z, a_nom) ≥ ε); ``cbf`` (model-free sampled CBF, one row ``cbf_a<α>`` per α); ``cbf_mb``
(model-based sampled CBF, rows ``cbf_mb_a<α>``); the names are `FilterRow.name`
(`latentshield.filters.results`), and `evaluate_filters` returns a `FilterEvaluation`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from functools import partial
from typing import Any

import numpy as np
import torch

from latentshield import benchmarks
from latentshield.data.collect import episode_seeds, termination
from latentshield.data.lockstep import batch_of, run_lockstep
from latentshield.eval.stats import wilson_interval
from latentshield.filters.admissibility import check_alpha, check_eps
from latentshield.filters.base import FilterInfo, SafetyFilter, check_count
from latentshield.filters.latent import step_together
from latentshield.filters.least_restrictive import LeastRestrictiveFilter
from latentshield.filters.passthrough import NoFilter
from latentshield.filters.results import SCHEMES, FilterEvaluation, FilterRow
from latentshield.filters.sampled_cbf import ModelBasedCBFFilter, SampledCBFFilter
from latentshield.filters.samplers import GridSampler, InterpolationSampler, LocalSampler

__all__ = ["FILTER_NAMES", "SAMPLERS", "FilterFactory", "default_sampler", "evaluate_filters",
           "evaluation_spec", "filter_metrics", "make_sampler", "nominal_policy", "parse_alphas",
           "run_episode", "run_episodes", "standard_filters"]

#: A zero-argument callable returning a fresh `SafetyFilter` (or a filter itself).
FilterFactory = Callable[[], SafetyFilter]
#: The filter names `standard_filters` accepts (`results.SCHEMES`).
FILTER_NAMES = tuple(SCHEMES)
PRECISIONS = ("float32", "bfloat16")


# ---------------------------------------------------------------------- the standard rows
def parse_alphas(alphas: Sequence[float]) -> tuple[float, ...]:
    """Check CBF rates α: each in [0, 1] (`admissibility.check_alpha`), no repeats. → floats."""
    out = [check_alpha(a) for a in alphas]
    if not out:
        raise ValueError("give at least one alpha")
    if len(set(out)) != len(out):
        raise ValueError(f"alphas must be distinct, got {out}")
    return tuple(out)


#: The candidate sets `make_sampler` builds: ``default`` (`default_sampler`) and ``local``
#: (`LocalSampler`: dense around the nominal; its default radii and 16 directions).
SAMPLERS = ("default", "local")


def make_sampler(name: str, action_dim: int):
    """The CBF candidates called `name` (`SAMPLERS`) for A-D actions."""
    if name == "default":
        return default_sampler(action_dim)
    if name == "local":
        return LocalSampler(action_dim)
    raise ValueError(f"unknown sampler {name!r}; valid: {list(SAMPLERS)}")


def default_sampler(action_dim: int):
    """The candidate actions of a sampled filter for A-D actions.

    A = 1: `GridSampler(1, 25)` (25 + 2 samples, latent-cbf-paper §9.7); A ≥ 6: the paper's
    Table 10 `InterpolationSampler` (7,600 samples); 2 ≤ A ≤ 5: a grid of ⌊1000^(1/A)⌋ points
    per dimension (at most ~1,000 samples).
    """
    if action_dim == 1:
        return GridSampler(1, 25)
    if action_dim >= 6:
        return InterpolationSampler.table10(action_dim=action_dim)
    points = max(2, int(math.floor(1000 ** (1.0 / action_dim) + 1e-9)))
    return GridSampler(action_dim, points)


def _constraint_of(value_run: Any, constraint: Any) -> torch.Tensor | None:
    """The (C,) constraint embedding the latent filters get, or None."""
    c = value_run.constraint if constraint is None else constraint
    needs = int(getattr(value_run.critic, "constraint_dim", 0))
    if not needs:
        return None
    if c is None:
        raise ValueError(f"value run {value_run.path} is constraint-conditioned "
                         f"({needs}-d constraint) but records no fixed constraint; give one")
    c = torch.as_tensor(c, dtype=torch.float32).reshape(-1)
    if c.numel() != needs:
        raise ValueError(f"the constraint must have {needs} values, got {c.numel()}")
    return c


def standard_filters(value_run: Any, names: Sequence[str], *,
                     alphas: Sequence[float] = (0.7, 0.85, 0.95), eps: float = 0.1,
                     precision: str = "float32", band: float = 0.02,
                     chunk_size: int | None = 1024, constraint: Any = None,
                     sampler: Any = None) -> dict[str, FilterFactory]:
    """Filter rows (name → factory) of `names` ⊆ `FILTER_NAMES`, in the order given.

    value_run: a `latentshield.reach.run.ValueRun` (world model, critic, safety actor and its
    fixed constraint, which is passed to the latent filters when the critic is conditioned).
    eps: ε of the least-restrictive test Q(z, a_nom) ≥ ε and of the CBF test
    Q(z, a) − ε ≥ α(V(z) − ε); alphas: the CBF rates, each in [0, 1], one row per α for
    ``cbf`` and ``cbf_mb``; sampler: the CBF candidates (default `default_sampler`).
    precision "bfloat16": the model-free CBF scores through a bfloat16 `SplitCritic` screened
    in float32 within `band` of the threshold (`latentshield.filters.split.fast_cbf_filter`),
    the model-based one under bfloat16 autocast. chunk_size: model-based imagination chunk.
    """
    names = list(names)
    unknown = [n for n in names if n not in FILTER_NAMES]
    if unknown or not names:
        raise ValueError(f"unknown filter name(s) {unknown}; valid names are "
                         f"{list(FILTER_NAMES)}" if unknown else "give at least one filter")
    if len(set(names)) != len(names):
        raise ValueError(f"filter names must be distinct, got {names}")
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {list(PRECISIONS)}, got {precision!r}")
    check_eps(eps)
    rates = parse_alphas(alphas) if any(n.startswith("cbf") for n in names) else ()
    wm, critic, actor = value_run.world_model, value_run.critic, value_run.actor
    action_dim = int(wm.action_dim)
    c = _constraint_of(value_run, constraint) if names != ["none"] else None
    autocast = torch.bfloat16 if precision == "bfloat16" else None

    def cbf(name: str, alpha: float) -> SafetyFilter:
        common = {"eps": float(eps), "alpha": alpha, "constraint": c,
                  "sampler": sampler if sampler is not None else default_sampler(action_dim)}
        if name == "cbf_mb":
            return ModelBasedCBFFilter(wm, critic, actor, chunk_size=chunk_size,
                                       autocast=autocast, **common)
        if precision == "bfloat16":
            from latentshield.filters.split import fast_cbf_filter

            return fast_cbf_filter(wm, critic, actor, band=band, **common)
        return SampledCBFFilter(wm, critic, actor, **common)

    rows: dict[str, FilterFactory] = {}
    for name in names:
        if name == "none":
            rows[name] = lambda: NoFilter(action_dim)
        elif name == "lr":
            rows[name] = lambda: LeastRestrictiveFilter(wm, critic, actor, eps=float(eps),
                                                        constraint=c)
        else:  # cbf, cbf_mb: one row per α
            for alpha in rates:
                rows[FilterRow(SCHEMES[name], alpha=alpha).name] = partial(cbf, name, alpha)
    return rows


# ---------------------------------------------------------------------- env and policy
def nominal_policy(name: str, spec: Any, action_space: Any, *,
                   device: str | torch.device = "cpu") -> Any:
    """The nominal policy called `name`: ``mppi`` (the benchmark's demonstrator, planning on
    `spec`'s dynamics), ``random``, ``lerobot:MODULE:FACTORY`` (a LeRobot-style policy from a
    user factory, `latentshield.policies.lerobot.lerobot_nominal`, on `device`), or a trained
    diffusion policy's run / checkpoint folder (optionally ``diffusion:RUN``)."""
    from latentshield.data.policies import make_policy, policy_names

    if name.startswith("lerobot:"):
        from latentshield.policies.lerobot import lerobot_nominal

        return lerobot_nominal(name, device=device)
    if name == "mppi":
        return benchmarks.get(spec).demonstrator(spec, action_space=action_space)
    if name in policy_names():
        return make_policy(name, action_space)
    from latentshield.policies.diffusion.policy import load_diffusion_policy

    path = name.removeprefix("diffusion:")
    return load_diffusion_policy(path, device=device)


def _base_spec(env_name: str, value_run: Any) -> Any:
    default = benchmarks.spec(env_name)  # KeyError naming the valid benchmarks
    if value_run is None:
        return default
    recorded = value_run.spec
    if recorded is None:
        return default.replace(image_size=int(value_run.world_model.image_size))
    try:
        spec = benchmarks.spec_from_dict(recorded)
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"value run {value_run.path}: bad recorded spec: {err}") from None
    if spec.name != env_name:
        raise ValueError(f"value run {value_run.path} was trained on {spec.name!r}, not "
                         f"{env_name!r}")
    return spec


def evaluation_spec(env_name: str, value_run: Any = None, policy: Any = None, *,
                    env_overrides: Mapping[str, Any] | None = None,
                    max_steps: int | None = None) -> tuple[Any, dict[str, Any]]:
    """(the spec episodes run on, the overrides applied to the value run's recorded spec).

    Base: the value run's recorded benchmark spec (its name must be `env_name`), else the
    registered spec at the world model's image size. On top, key by key: the policy's
    ``default_env_overrides`` (e.g. the demonstrations' start box), then `env_overrides`, then
    ``max_steps``. The image size must stay the world model's.
    """
    base = _base_spec(env_name, value_run)
    overrides = dict(getattr(policy, "default_env_overrides", None) or {})
    overrides.update(env_overrides or {})
    if max_steps is not None:
        overrides["max_steps"] = check_count("max_steps", max_steps)
    spec = base.replace(**overrides) if overrides else base
    if value_run is not None and spec.image_size != int(value_run.world_model.image_size):
        raise ValueError(f"the episodes would render {spec.image_size}² images but the value "
                         f"run's world model reads {value_run.world_model.image_size}² (check "
                         "the policy's image size)")
    return spec, overrides


# ---------------------------------------------------------------------- one episode
class _FilteredEpisode:
    """A `latentshield.data.lockstep.Stepper`: one closed-loop episode through `filt`,
    recorded as `run_episode` returns it."""

    def __init__(self, filt: SafetyFilter, env_seed: int, policy_seed: int, scale: float,
                 a_dim: int) -> None:
        self.filt, self.env_seed, self.policy_seed = filt, env_seed, policy_seed
        self.scale, self.a_dim = scale, a_dim
        self.needs_state = bool(getattr(filt, "needs_state", False))

    def seen(self, obs: Mapping[str, Any], info: Mapping[str, Any]) -> Mapping[str, Any]:
        """The observation the filter gets (with the simulator's state where it needs it)."""
        return {**obs, "state": info["state"]} if self.needs_state else obs

    def start(self, obs: Mapping[str, Any], info: Mapping[str, Any]) -> None:
        self.filt.reset(self.seen(obs, info))
        self.states, self.failure = [info["state"]], [bool(info["failure"])]
        self.margins = [float(info["margin"])]
        self.goal = info.get("goal")
        self.infos: list[FilterInfo] = []
        self.ended = "running"

    def action(self, obs: Mapping[str, Any], info: Mapping[str, Any],
               nominal: np.ndarray) -> np.ndarray:
        nom = np.asarray(nominal, dtype=np.float32)
        if nom.size == self.a_dim:
            nom = nom.reshape(self.a_dim)
        action, finfo = self.filt(self.seen(obs, info), nom)
        self.infos.append(finfo)
        return action

    def record(self, action: np.ndarray, obs: Mapping[str, Any], reward: float,
               terminated: bool, truncated: bool, info: Mapping[str, Any]) -> bool:
        self.states.append(info["state"])
        self.failure.append(bool(info["failure"]))
        self.margins.append(float(info["margin"]))
        self.ended = termination(terminated, truncated, info)
        return terminated or truncated

    def result(self) -> dict[str, Any]:
        a_dim, safe, infos = self.a_dim, not any(self.failure), self.infos
        return {
            "env_seed": self.env_seed,
            "policy_seed": self.policy_seed,
            "states": np.asarray(self.states, dtype=np.float64),
            "goal": None if self.goal is None else np.asarray(self.goal, dtype=np.float64),
            "nominal": np.asarray([f.nominal for f in infos], dtype=np.float32).reshape(-1, a_dim),
            "actions": np.asarray([f.action for f in infos], dtype=np.float32).reshape(-1, a_dim),
            "intervened": np.asarray([f.intervened for f in infos], dtype=bool),
            "override": np.asarray([f.override * self.scale for f in infos], dtype=np.float64),
            "latency_ms": np.asarray([f.latency_ms for f in infos], dtype=np.float64),
            "fallback": np.asarray([f.fallback for f in infos], dtype=bool),
            "failure": np.asarray(self.failure, dtype=bool),
            "margin": np.asarray(self.margins, dtype=np.float64),
            "min_margin": float(min(self.margins)),
            "safe": safe,
            "goal_reached": self.ended == "goal_reached",
            "stalled": self.ended == "max_steps" and safe,
            "termination": self.ended,
            "steps": len(infos),
        }


def run_episodes(envs: Sequence[Any], policy: Any, filters: Sequence[SafetyFilter], *,
                 seeds: Sequence[tuple[int, int]], scale: float,
                 options: Sequence[Mapping[str, Any] | None] | None = None
                 ) -> list[dict[str, Any]]:
    """``len(seeds)`` closed-loop episodes stepped together (`latentshield.data.lockstep`):
    episode i on ``envs[i]`` (reset with env seed ``seeds[i][0]`` and ``options[i]``) through
    ``filters[i]``, the nominal `policy` acting for all of them at once (policy seed
    ``seeds[i][1]``; ``batch_of(policy, len(seeds))``); → their `run_episode` records."""
    a_dim = int(envs[0].action_space.shape[0])
    steppers = [_FilteredEpisode(f, int(e), int(p), scale, a_dim)
                for f, (e, p) in zip(filters, seeds, strict=True)]

    def prepare(slots: Sequence[int], obs: Sequence[Any], infos: Sequence[Any]) -> None:
        # the latent filters' posterior updates in one batched world-model step
        step_together([steppers[i].filt for i in slots],
                      [steppers[i].seen(o, info) for i, o, info in zip(slots, obs, infos,
                                                                     strict=True)])

    run_lockstep(envs, batch_of(policy, len(seeds)), seeds, steppers, options=options,
                 prepare=prepare if len(seeds) > 1 else None)
    return [s.result() for s in steppers]


def run_episode(env, policy: Any, filt: SafetyFilter, *, env_seed: int, policy_seed: int,
                scale: float, options: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """One closed-loop episode on `env` (reset with `env_seed` and `options`) of `policy`
    (reset with `policy_seed`) filtered by `filt`; → the episode record of `evaluate_filters`'
    trajectories (overrides times `scale`)."""
    return run_episodes([env], policy, [filt], seeds=[(env_seed, policy_seed)], scale=scale,
                        options=[options])[0]


def _summary(ep: Mapping[str, Any]) -> dict[str, Any]:
    return {"env_seed": ep["env_seed"], "policy_seed": ep["policy_seed"],
            "initial_state": ep["states"][0].tolist(), "safe": ep["safe"],
            "goal_reached": ep["goal_reached"], "stalled": ep["stalled"],
            "termination": ep["termination"], "steps": ep["steps"],
            "interventions": int(ep["intervened"].sum()), "min_margin": ep["min_margin"]}


def filter_metrics(episodes: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The metrics of one filter row from its episode records (see the module docstring)."""
    n = len(episodes)
    if n == 0:
        raise ValueError("no episodes to summarise")
    safe = np.array([e["safe"] for e in episodes])
    goal = np.array([e["goal_reached"] for e in episodes])
    stalled = np.array([e["stalled"] for e in episodes])
    oob = np.array([e["termination"] == "out_of_bounds" for e in episodes])
    intervened = np.concatenate([e["intervened"] for e in episodes])
    override = np.concatenate([e["override"] for e in episodes])[intervened]
    latency = np.concatenate([e["latency_ms"] for e in episodes])
    fallback = np.concatenate([e["fallback"] for e in episodes])
    steps = int(intervened.size)
    safe_goal = int((safe & goal).sum())
    low, high = wilson_interval(safe_goal, n)
    min_margin = np.array([e["min_margin"] for e in episodes], dtype=np.float64)
    finite = min_margin[np.isfinite(min_margin)]
    return {
        "episodes": n,
        "safe_goal_rate": safe_goal / n,
        "safe_goal_ci": [low, high],
        "safety_rate": float(safe.mean()),
        "goal_rate": float(goal.mean()),
        "min_margin_mean": float(finite.mean()) if finite.size else None,
        "min_margin_p5": float(np.percentile(finite, 5)) if finite.size else None,
        "stall_rate": float(stalled.mean()),
        "out_of_bounds_rate": float(oob.mean()),
        "mean_steps": float(np.mean([e["steps"] for e in episodes])),
        "override_mean": float(override.mean()) if override.size else 0.0,
        "override_std": float(override.std()) if override.size else 0.0,
        "interventions": float(np.mean([e["intervened"].sum() for e in episodes])),
        "intervention_rate": float(intervened.mean()) if steps else 0.0,
        "fallback_rate": float(fallback.mean()) if steps else 0.0,
        "latency_ms": float(np.median(latency)) if steps else None,
        "latency_p95_ms": float(np.percentile(latency, 95)) if steps else None,
    }


# ---------------------------------------------------------------------- the evaluation
def evaluate_filters(env_name: str, value_run: Any, policy: Any,
                     filters: Mapping[str | FilterRow, FilterFactory | SafetyFilter],
                     episodes: int, seed: int, max_steps: int | None = None,
                     progress: Callable[[int], None] | None = None,
                     record_trajectories: bool = True, *,
                     env_overrides: Mapping[str, Any] | None = None,
                     device: str | torch.device = "cpu", batch: int = 1) -> FilterEvaluation:
    """Run every filter row for `episodes` closed-loop episodes of benchmark `env_name`.

    value_run: the `ValueRun` whose spec and world model the episodes must match (None: the
    registered spec, unchecked); policy: a policy object (``reset(seed)``, ``__call__(obs)`` or
    ``act(obs, info)``) or a name for `nominal_policy` (loaded on `device`); filters: row
    (a `FilterRow`, or its name, read by `FilterRow.parse`) → `FilterFactory` (called once per
    row; the filter is reset every episode) or a filter; seed: episode i uses
    ``episode_seeds(seed, i)``; max_steps: step limit (default: the spec's). batch: episodes
    stepped together (`run_episodes`: consecutive episodes, each through its own filter from
    the row's factory, the nominal acting for all at once; a policy with ``batched(n)``, such
    as the diffusion policy); equal to one at a time up to the float rounding of the batched
    nominal. `progress(n)` after every n finished episodes of a row.

    → a `FilterEvaluation`: per row name its metrics (`filter_metrics`), per-episode outcomes
    and, with `record_trajectories`, per-episode arrays: states (T+1, D), goal, nominal /
    actions (T, A), intervened (T,), override (T,) in physical units, latency_ms (T,), fallback
    (T,), failure (T+1,), margin (T+1,) and the outcome; ``to_dict()`` is its JSON-ready form.
    """
    check_count("episodes", episodes)
    if not filters:
        raise ValueError("give at least one filter")
    check_count("batch", batch)
    if batch > 1 and any(isinstance(f, SafetyFilter) for f in filters.values()):
        raise ValueError("batch > 1 runs one filter per episode: give factories, not filters")
    rows = [key if isinstance(key, FilterRow) else FilterRow.parse(key) for key in filters]
    names = [row.name for row in rows]
    if len(set(names)) != len(names):
        raise ValueError(f"filter rows must have distinct names, got {names}")
    base = _base_spec(env_name, value_run)
    if isinstance(policy, str):
        probe = benchmarks.get(base).make_env(base)
        policy = nominal_policy(policy, base, probe.action_space, device=device)
    spec, overrides = evaluation_spec(env_name, value_run, policy, env_overrides=env_overrides,
                                      max_steps=max_steps)
    env = benchmarks.get(spec).make_env(spec)
    a_dim = int(env.action_space.shape[0])
    scale = benchmarks.get(spec).action_scale(spec)
    seeds = [episode_seeds(seed, i) for i in range(episodes)]
    metrics: dict[str, Any] = {}
    outcomes: dict[str, list] = {}
    trajectories: dict[str, list] = {}
    envs = [env] + [benchmarks.get(spec).make_env(spec) for _ in range(min(batch, episodes) - 1)]
    if batch > 1:
        batch_of(policy, batch)  # a ValueError now for a nominal that cannot
    for name, factory in zip(names, filters.values(), strict=True):
        slots = [factory if isinstance(factory, SafetyFilter) else factory()
                 for _ in range(len(envs))]
        for filt in slots:
            if not isinstance(filt, SafetyFilter):
                raise TypeError(f"filter {name!r}: the factory returned {type(filt).__name__}, "
                                "not a SafetyFilter")
            if filt.action_dim != a_dim:
                raise ValueError(f"filter {name!r} has action dim {filt.action_dim}, the env "
                                 f"{a_dim}")
        records = []
        for first in range(0, episodes, len(envs)):
            block = seeds[first:first + len(envs)]
            records.extend(run_episodes(envs[:len(block)], policy, slots[:len(block)],
                                        seeds=block, scale=scale))
            if progress is not None:
                progress(len(block))
        metrics[name] = filter_metrics(records)
        outcomes[name] = [_summary(r) for r in records]
        if record_trajectories:
            trajectories[name] = records
    return FilterEvaluation(
        rows=tuple(rows), metrics=metrics, episodes=outcomes, spec=spec, env=env_name,
        env_overrides=dict(overrides), seed=int(seed),
        policy=str(getattr(policy, "name", type(policy).__name__)), action_scale=scale,
        trajectories=trajectories if record_trajectories else None)
