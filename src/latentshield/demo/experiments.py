"""The experiments as stage chains: the two papers' (anysafe; latent-cbf with its workspace
variant), pusht (latent-cbf's chain on the PushT keep-out task) and pusht-anysafe (anysafe's
on PushT with the zone as a run-time constraint)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from latentshield import benchmarks
from latentshield.demo.config import EXPERIMENTS
from latentshield.demo.pipeline import ChainStopped, Pipeline
from latentshield.demo.stages.data import (
    batch_key,
    collect_stage,
    filter_batch_key,
    gt_stage,
    hj_stage,
    merge_stage,
    nominal_stage,
    rollouts_stage,
)
from latentshield.demo.stages.filters import (
    bench_stage,
    closed_loop_stage,
    filter_plan,
    filters_available,
    filters_stage,
    oracle_plan,
)
from latentshield.demo.stages.training import (
    calibrate_stage,
    margin_config,
    margin_stage,
    policy_config,
    policy_stage,
    value_config,
    value_stage,
    wm_config,
    wm_stage,
    wm_stage_key,
)


def _collect(p: Pipeline, spec, env: str, policy: str = "random") -> dict[str, Any]:
    """The stage every experiment begins with: random-action episodes (``collect``; `policy`
    "random" or "random_held", in the key only where not "random"). Returns the parameters
    every collection of `env` shares."""
    cfg = p.cfg
    base = {"env": env, "spec": spec.to_dict(), "max_steps": cfg.max_steps, "seed": cfg.seed}
    own = {} if policy == "random" else {"policy": policy}
    p.run("collect", {**base, "episodes": cfg.episodes, **own}, [],
          collect_stage(env, cfg, p.tick("collect", cfg.episodes), policy=policy))
    return base


def _collect_and_gt(p: Pipeline, spec, env: str, policy: str = "random") -> dict[str, Any]:
    """`_collect`, then the ground truth (``gt``): how the Dubins experiments begin."""
    cfg = p.cfg
    base = _collect(p, spec, env, policy)
    p.run("gt", {"env": env, "grid": cfg.grid, "gamma": cfg.gamma}, [],
          gt_stage(env, cfg, cfg.gamma))
    return base


def _projector_chain(p: Pipeline, data: str, unit: str = "m", paper: bool = True,
                     similarity_unit: float = 1.0) -> tuple[Path, Path]:
    """anysafe's world model on the store of stage `data`, its failure projector and the
    conformal calibration (stages ``wm``, ``proj``, ``calibrate``; its figure in `unit`, with
    the paper's columns if `paper`); → (wm run, projector run)."""
    cfg = p.cfg
    wm_run = _world_model(p, data)
    proj_cfg = margin_config(cfg, "projector")
    # the benchmark's similarity unit shapes the projector's targets: in the key where it is
    # not the metre (so that the Dubins keys stay as they were)
    proj_key: dict[str, Any] = {"config": proj_cfg.to_dict()}
    if similarity_unit != 1.0:
        proj_key["similarity_unit"] = similarity_unit
    p.run("proj", proj_key, ["wm"],
          margin_stage(cfg, "projector", wm_run, p.tick("proj", proj_cfg.steps)))
    proj_run = p.folder("proj") / "run"
    p.run("calibrate", {"radii": cfg.calib_radii, "alpha": cfg.calib_alpha,
                        "frames": cfg.calib_frames, "splits": cfg.calib_splits, "unit": "frame",
                        "confidence": cfg.calib_confidence, "seed": cfg.seed}, ["proj"],
          calibrate_stage(cfg, wm_run, proj_run, unit=unit, paper=paper))
    return wm_run, proj_run


def _closed_loop(p: Pipeline, key: dict[str, Any], upstream: list[str], **kw: Any) -> None:
    """anysafe eq. 8 in closed loop (``closed-loop``) on the conditioned value and the
    calibration; `key`: the experiment's own key entries, `kw`: `closed_loop_stage`'s. The key
    holds the fallback's commitment, rule, hysteresis and switch only where not the defaults
    (earlier keys stay)."""
    cfg = p.cfg
    n = cfg.closed_loop_episodes
    defaults = {"commit": None, "rule": "best", "hysteresis": None, "switch": "value"}
    changed = {k: getattr(cfg, f"closed_loop_{k}") for k, d in defaults.items()
               if getattr(cfg, f"closed_loop_{k}") != d}
    p.run("closed-loop", {"episodes": n, "max_steps": cfg.max_steps,
                          "margin": cfg.closed_loop_margin, **key, **filter_batch_key(cfg),
                          **changed}, ["value-cond", "calibrate", *upstream],
          closed_loop_stage(cfg, p.folder("value-cond") / "run", p.folder("calibrate"),
                            p.tick("closed-loop", n * (len(cfg.calib_radii) + 1)), **kw))


def run_anysafe(p: Pipeline, spec, env: str) -> None:
    cfg = p.cfg
    _collect_and_gt(p, spec, env, cfg.anysafe_collect)
    if cfg.hj_check:
        try:
            import hj_reachability  # noqa: F401
        except ImportError:
            p.skip("hj", "hj_reachability not installed")
        else:
            p.run("hj", {"grid": cfg.grid}, [], hj_stage(cfg))
    wm_run, proj_run = _projector_chain(p, "collect")
    value_cfg = value_config(cfg)
    evals = {k: getattr(cfg, k) for k in ("eval_grid", "eval_headings", "eval_constraints",
                                          "eval_starts", "eval_gt_grid")}
    # The similarity margin's δ: the nominal one, or the calibrated one at the constraint radius.
    cal = p.folder("calibrate") if cfg.value_delta == "calibrated" else None
    evals["value_delta"] = cfg.value_delta
    # the value stages read the calibration only with value_delta "calibrated"
    value_up = ["proj", "calibrate"] if cal is not None else ["proj"]
    cond_cfg = value_config(cfg, conditioned=True)
    p.run("value-cond", {"config": cond_cfg.to_dict(), "conditioned": True, **evals}, value_up,
          value_stage(cfg, wm_run, proj_run, p.tick("value-cond", cond_cfg.updates),
                      conditioned=True, calibration=cal))
    p.run("value-fixed", {"config": value_cfg.to_dict(), "fixed_constraint": [0.0, 0.0],
                          **evals}, value_up,
          value_stage(cfg, wm_run, proj_run, p.tick("value-fixed", value_cfg.updates),
                      fixed_constraint=(0.0, 0.0), calibration=cal))
    _closed_loop(p, {"constraints": cfg.closed_loop_constraints, "grid": cfg.grid,
                     # keys as before for anysafe's own fallback
                     **({} if cfg.closed_loop_fallback == "actor" else
                        {"fallback": cfg.closed_loop_fallback}),
                     **({"horizon": cfg.closed_loop_horizon}
                        if cfg.closed_loop_fallback == "lookahead" else {})}, [])


def _demos_and_policy(p: Pipeline, base: dict[str, Any], env: str, demonstrator: str
                      ) -> Path:
    """`demonstrator`'s episodes (``demos``) and the diffusion policy trained on them
    (``policy``); → the policy run."""
    cfg = p.cfg
    p.run("demos", {**base, "policy": demonstrator, "episodes": cfg.demo_episodes}, [],
          collect_stage(env, cfg, p.tick("demos", cfg.demo_episodes), policy=demonstrator,
                        episodes=cfg.demo_episodes))
    demos = p.folder("demos") / "store"
    p.need("demos")
    policy_cfg = policy_config(cfg, demos)
    p.run("policy", {"config": policy_cfg.to_dict()}, ["demos"],
          policy_stage(cfg, demos, p.tick("policy", policy_cfg.steps)))
    return p.folder("policy") / "run"


def _world_model(p: Pipeline, data: str) -> Path:
    """The world model (``wm``) on the store of stage `data`; → its run."""
    store = p.folder(data) / "store"
    p.need(data)
    wm_cfg = wm_config(p.cfg, store)
    p.run("wm", wm_stage_key(p.cfg, wm_cfg), [data],
          wm_stage(p.cfg, store, p.tick("wm", wm_cfg.total_steps)))
    return p.folder("wm") / "run"


def _nominal_and_world_model(p: Pipeline, base: dict[str, Any], env: str,
                             demonstrator: str) -> tuple[Path, Path, Path]:
    """demonstrations → diffusion policy → checkpoint rollouts → merged data → world model, and
    the nominal policy's own episodes; → (policy run, world-model run, nominal store)."""
    cfg = p.cfg
    policy_run = _demos_and_policy(p, base, env, demonstrator)
    n_ckpt = len(p.metrics["policy"].get("checkpoints") or []) or 1
    p.run("rollouts", {**base, "episodes_per_checkpoint": cfg.rollout_episodes,
                       **batch_key(cfg)}, ["policy"],
          rollouts_stage(cfg, env, policy_run, p.tick("rollouts", n_ckpt * cfg.rollout_episodes)))
    sources = [p.folder(s) / "store" for s in ("collect", "demos", "rollouts")]
    p.run("merge", {"seed": cfg.seed}, ["collect", "demos", "rollouts"], merge_stage(sources, cfg))
    wm_run = _world_model(p, "merge")
    p.run("nominal", {**base, "episodes": cfg.nominal_episodes, **batch_key(cfg)}, ["policy"],
          nominal_stage(cfg, env, policy_run, p.tick("nominal", cfg.nominal_episodes)))
    return policy_run, wm_run, p.folder("nominal") / "store"


def _margins_and_values(p: Pipeline, wm_run: Path, nominal_store: Path, policy_run: Path,
                        evals: dict[str, Any] | None) -> Any:
    """The GP and classifier margins and a value with nominal mixing on each (evaluated
    against the ground truth with `evals`' settings; None: a benchmark without one);
    → the value config."""
    cfg = p.cfg
    value_cfg = value_config(cfg)
    # GP first: the second lane's value seeds wait for its margin
    for kind, tag in (("gp", "gp"), ("classifier", "nogp")):
        margin_cfg = margin_config(cfg, kind)
        p.run(f"margin-{kind}", {"config": margin_cfg.to_dict()}, ["wm", "nominal"],
              margin_stage(cfg, kind, wm_run, p.tick(f"margin-{kind}", margin_cfg.steps),
                           eval_data=nominal_store))
        p.run(f"value-{tag}", {"config": value_cfg.to_dict(),
                               **(evals if evals is not None else {"evaluate": False})},
              [f"margin-{kind}", "policy"],
              value_stage(cfg, wm_run, p.folder(f"margin-{kind}") / "run",
                          p.tick(f"value-{tag}", value_cfg.updates), policy_run=policy_run,
                          evaluate=evals is not None))
    return value_cfg


def run_latent_cbf(p: Pipeline, spec, env: str) -> None:
    cfg = p.cfg
    base = _collect_and_gt(p, spec, env)
    policy_run, wm_run, nominal_store = _nominal_and_world_model(p, base, env, "mppi")
    evals = {k: getattr(cfg, k) for k in ("eval_grid", "eval_headings", "eval_gt_grid",
                                          "eval_starts")}
    value_cfg = _margins_and_values(p, wm_run, nominal_store, policy_run, evals)
    for seed in cfg.value_seeds[1:]:  # the GP value again, another value-training seed
        seed_cfg = value_config(cfg, seed)
        p.run(f"value-gp-s{seed}", {"config": seed_cfg.to_dict(), **evals}, ["margin-gp", "policy"],
              value_stage(cfg, wm_run, p.folder("margin-gp") / "run",
                          p.tick(f"value-gp-s{seed}", seed_cfg.updates),
                          policy_run=policy_run, seed=seed))
    from latentshield.filters.bench import n_cells

    p.run("bench", {k: getattr(cfg, k) for k in ("bench_samples", "bench_repeats",
                                                 "bench_hidden", "bench_feature_dim")}, [],
          bench_stage(cfg, p.tick("bench", n_cells(len(cfg.bench_samples)))))
    missing = filters_available()
    if missing is not None:
        p.skip("filters", missing)
        return
    _filters(p, env, policy_run)
    if cfg.workspace:
        _workspace(p, env, wm_run, nominal_store, policy_run, value_cfg, evals)


def run_pusht(p: Pipeline, spec, env: str) -> None:
    """PushT keep-out (issue 16): the latent-cbf chain on a contact task, from images alone.
    There is no grid ground truth for a 5-D contact system: no ``gt`` stage, values are not
    evaluated on a grid, and the filters stage has no oracle rows; its closed loop is scored
    against the privileged label."""
    base = _collect(p, spec, env)
    policy_run, wm_run, nominal_store = _nominal_and_world_model(p, base, env, "pusht_demo")
    _margins_and_values(p, wm_run, nominal_store, policy_run, None)
    missing = filters_available()
    if missing is not None:
        p.skip("filters", missing)
        return
    _filters(p, env, policy_run, truth=False)


def run_pusht_anysafe(p: Pipeline, spec, env: str) -> None:
    """PushT with the zone as a run-time constraint (issue 16 point 2), anysafe's chain on a
    contact task: random episodes and scripted demonstrations (the T pushed to the goal) →
    world model, failure projector and conformal calibration of the block's position →
    constraint-conditioned value, trained without the frames near the evaluation zones
    (`DemoConfig.closed_loop_zones`, chosen before training) → eq. 8 in closed loop at those
    zones with the diffusion policy of the demonstrations as the nominal. No ground truth: the
    value is not evaluated on a grid, the closed loop is scored by the block's true position."""
    cfg = p.cfg
    policy_run = _demos_and_policy(p, _collect(p, spec, env), env, "pusht_demo")
    p.run("merge", {"seed": cfg.seed}, ["collect", "demos"],
          merge_stage([p.folder(s) / "store" for s in ("collect", "demos")], cfg))
    sim_unit = float(benchmarks.get(spec).similarity_unit(spec))
    wm_run, proj_run = _projector_chain(p, "merge", "px", paper=False, similarity_unit=sim_unit)
    zones = [list(z) for z in cfg.closed_loop_zones]
    cond_cfg = value_config(cfg, conditioned=True)
    p.run("value-cond", {"config": cond_cfg.to_dict(), "conditioned": True,
                         "exclude": zones, "exclude_radius": cfg.zone_near}, ["proj"],
          value_stage(cfg, wm_run, proj_run, p.tick("value-cond", cond_cfg.updates),
                      conditioned=True, evaluate=False, exclude=zones or None,
                      exclude_radius=cfg.zone_near))
    _closed_loop(p, {"zones": zones, "near": cfg.zone_near, "fallback": cfg.closed_loop_fallback,
                     "horizon": cfg.closed_loop_horizon}, ["policy"], policy_run=policy_run,
                 truth=False)


def _workspace(p: Pipeline, env: str, wm_run: Path, nominal_store: Path, policy_run: Path,
               value_cfg: Any, evals: dict[str, Any]) -> None:
    """The workspace variant (issue 13, item 4): leaving the arena is a failure. Same images,
    so the same world model; its own ground truth (``gt-ws``), GP margin on relabelled data
    (``margin-gp-ws``), value (``value-gp-ws``) and closed loop (``filters-ws``)."""
    cfg = p.cfg
    ws = {"fail_outside_bounds": True}
    p.run("gt-ws", {"env": env, "grid": cfg.grid, "gamma": cfg.gamma, "overrides": ws}, [],
          gt_stage(env, cfg, cfg.gamma, **ws))
    margin_cfg = margin_config(cfg, "gp")
    label_spec = benchmarks.spec(env, image_size=cfg.image_size, **ws)
    p.run("margin-gp-ws", {"config": margin_cfg.to_dict(), "label_spec": label_spec.to_dict()},
          ["wm", "nominal"],
          margin_stage(cfg, "gp", wm_run, p.tick("margin-gp-ws", margin_cfg.steps),
                       eval_data=nominal_store, label_spec=label_spec))
    p.run("value-gp-ws", {"config": value_cfg.to_dict(), **evals}, ["margin-gp-ws", "policy"],
          value_stage(cfg, wm_run, p.folder("margin-gp-ws") / "run",
                      p.tick("value-gp-ws", value_cfg.updates), policy_run=policy_run))
    _filters(p, env, policy_run, "-ws")


def _filters(p: Pipeline, env: str, policy_run: Path, variant: str = "",
             truth: bool = True) -> None:
    """The closed-loop filters stage (``filters`` or, for the workspace variant,
    ``filters-ws``): every row group of `filter_plan` and, with the ground truth (`truth`),
    the oracle rows."""
    cfg = p.cfg
    plan = filter_plan(cfg, variant, extra=truth)
    values = sorted({g["value"] for g in plan})
    folders = {v: p.folder(v) for v in values}
    n_latent = sum(len(g["alphas"]) + len(g["names"]) - 1 for g in plan)
    n_oracle = sum(1 + len(a) for _, a in oracle_plan(1.0, cfg, variant)) if truth else 0
    params = {"plan": plan, "episodes": cfg.filter_episodes, "max_steps": cfg.max_steps,
              "eps_quantile": cfg.filter_eps_quantile, "alphas": cfg.filter_alphas,
              **({"oracle_eps": cfg.oracle_eps} if truth else {}), **filter_batch_key(cfg),
              **({} if cfg.filter_sampler == "default" else {"sampler": cfg.filter_sampler})}
    gt = [f"gt{variant}"] if truth else []
    p.run(f"filters{variant}", params, [*values, *gt, "demos"],
          filters_stage(cfg, env, folders, policy_run, p.folder(gt[0]) if gt else None,
                        p.folder("demos") / "store",
                        p.tick(f"filters{variant}", (n_latent + n_oracle) *
                               cfg.filter_episodes), variant))


#: each experiment's lanes: a lane name → whether it owns a stage; the first lane owns what the
#: others do not. With `run_demo(jobs > 1)` each lane runs in its own process (after the first
#: lanes of every experiment), waiting for the upstream stages of the lanes before it.
LANES: dict[str, tuple[str, ...]] = {"latent-cbf": ("main", "seeds-ws"), "anysafe": ("main",),
                                     "pusht": ("main",), "pusht-anysafe": ("main",)}


def lane_owns(exp: str, lane: str, stage: str) -> bool:
    """Whether `lane` of experiment `exp` computes `stage`. latent-cbf's second lane
    (``seeds-ws``) takes the GP value's further seeds and the workspace variant, which need only
    the world model, the nominal data, the policy and the GP margin of the first."""
    if exp == "latent-cbf":
        second = stage.startswith("value-gp-s") or stage.endswith("-ws")
        return second if lane == "seeds-ws" else not second
    return lane == "main"


#: each experiment's stages in the order its chain runs them (some only under a config, e.g.
#: ``hj`` with `DemoConfig.hj_check`, ``value-gp-s<k>`` per further value seed); a test holds
#: the chains to it, and ``demo --until`` is checked against it
STAGES: dict[str, tuple[str, ...]] = {
    "anysafe": ("collect", "gt", "hj", "wm", "proj", "calibrate", "value-cond", "value-fixed",
                "closed-loop"),
    "latent-cbf": ("collect", "gt", "demos", "policy", "rollouts", "merge", "wm", "nominal",
                   "margin-gp", "value-gp", "margin-classifier", "value-nogp", "value-gp-s1",
                   "bench", "filters", "gt-ws", "margin-gp-ws", "value-gp-ws", "filters-ws"),
    "pusht": ("collect", "demos", "policy", "rollouts", "merge", "wm", "nominal", "margin-gp",
              "value-gp", "margin-classifier", "value-nogp", "filters"),
    "pusht-anysafe": ("collect", "demos", "policy", "merge", "wm", "proj", "calibrate",
                      "value-cond", "closed-loop"),
}


def check_until(experiments: tuple[str, ...], until: str | None) -> None:
    """Refuse an `until` that is not a stage of every one of `experiments` (ValueError)."""
    if until is None:
        return
    lacking = [e for e in experiments if until not in STAGES[e]]
    if lacking:
        shared = sorted(set.intersection(*(set(STAGES[e]) for e in experiments)))
        raise ValueError(f"{until!r} is not a stage of {', '.join(lacking)}; stages of every "
                         f"chosen experiment: {', '.join(shared) or 'none'}")


def run_experiment(p: Pipeline) -> tuple[Pipeline, Any]:
    """Run the stages of `p`'s experiment; → (p, the benchmark spec they used). With
    ``p.until`` it returns once that stage is done."""
    p.cfg = p.cfg.for_experiment(p.exp)
    env = EXPERIMENTS[p.exp]
    spec = benchmarks.spec(env, image_size=p.cfg.image_size)
    try:
        {"anysafe": run_anysafe, "latent-cbf": run_latent_cbf, "pusht": run_pusht,
         "pusht-anysafe": run_pusht_anysafe}[p.exp](p, spec, env)
    except ChainStopped:
        pass  # the chain ended at p.until, as asked
    return p, spec
