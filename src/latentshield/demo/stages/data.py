"""The stages that make data: episodes (random, MPPI, checkpoint rollouts, nominal), merged
stores and the ground truth."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from latentshield.demo.config import DemoConfig


def collect_stage(env: str, cfg: DemoConfig, progress: Callable[[int], None], *,
                  policy: str = "random", episodes: int | None = None, seed: int | None = None
                  ) -> Callable[[Path], dict[str, Any]]:
    def run(folder: Path) -> dict[str, Any]:
        from latentshield.data import collect
        from latentshield.data.policies import policy_names

        summary = collect(env, policy, episodes=episodes or cfg.episodes, out=folder / "store",
                          max_steps=cfg.max_steps, seed=cfg.seed if seed is None else seed,
                          workers=cfg.workers, env_overrides={"image_size": cfg.image_size},
                          overwrite=True, progress=progress)
        m = {k: summary[k] for k in ("episodes", "steps", "seconds", "terminations")
             if k in summary}
        m["policy"] = policy if policy in policy_names() else "diffusion"
        return m

    return run


def gt_stage(env: str, cfg: DemoConfig, gamma: float, **overrides: Any
             ) -> Callable[[Path], dict[str, Any]]:
    def run(folder: Path) -> dict[str, Any]:
        from latentshield import benchmarks
        from latentshield.groundtruth import solve

        vf = solve(benchmarks.spec(env, **overrides), n=cfg.grid, gamma=gamma, device=cfg.device)
        vf.save(folder)
        return vf.metrics()

    return run


def hj_stage(cfg: DemoConfig) -> Callable[[Path], dict[str, Any]]:
    def run(folder: Path) -> dict[str, Any]:
        from latentshield import benchmarks
        from latentshield.groundtruth import hj_brt, solve, unsafe_iou

        spec = benchmarks.spec("dubins-anysafe")
        vf = solve(spec, n=cfg.grid, gamma=1.0)
        v_hj, seconds = hj_brt(spec, vf.grid, horizon=2.0, return_seconds=True)
        iou = unsafe_iou(vf.V, v_hj, vf.grid, box=1.0)
        return {"iou": float(iou), "hj_seconds": float(seconds), "grid": cfg.grid}

    return run


def rollouts_stage(cfg: DemoConfig, env: str, policy_run: Path,
                   progress: Callable[[int], None]) -> Callable[[Path], dict[str, Any]]:
    def run(folder: Path) -> dict[str, Any]:
        from latentshield.policies.diffusion import rollout_checkpoints

        summary = rollout_checkpoints(policy_run, env, cfg.rollout_episodes, folder / "store",
                                      seed=cfg.seed, workers=cfg.workers, max_steps=cfg.max_steps,
                                      env_overrides={"image_size": cfg.image_size},
                                      overwrite=True, progress=progress, batch=cfg.rollout_batch)
        return {k: v for k, v in summary.items() if k not in ("out", "run")}

    return run


def batch_key(cfg: DemoConfig) -> dict[str, Any]:
    """What the stages that step the diffusion policy add to their keys: ``batch`` where
    `DemoConfig.rollout_batch` is above 1 (keys of one-at-a-time runs stay as they were)."""
    return _batch_entry(cfg.rollout_batch)


def _batch_entry(n: int) -> dict[str, Any]:
    return {"batch": n} if n > 1 else {}


def filter_batch(cfg: DemoConfig) -> int:
    """Episodes the filters and closed-loop stages step together: `DemoConfig.filter_batch`,
    else `DemoConfig.rollout_batch`."""
    return cfg.rollout_batch if cfg.filter_batch is None else cfg.filter_batch


def filter_batch_key(cfg: DemoConfig) -> dict[str, Any]:
    """`batch_key` for the filters and closed-loop stages: ``batch`` where `filter_batch` is
    above 1."""
    return _batch_entry(filter_batch(cfg))


def merge_stage(sources: list[Path], cfg: DemoConfig) -> Callable[[Path], dict[str, Any]]:
    def run(folder: Path) -> dict[str, Any]:
        from latentshield.data import merge_stores

        summary = merge_stores(sources, folder / "store", seed=cfg.seed, overwrite=True)
        return {k: v for k, v in summary.items() if k != "out"}

    return run


def nominal_stage(cfg: DemoConfig, env: str, policy_run: Path,
                  progress: Callable[[int], None]) -> Callable[[Path], dict[str, Any]]:
    def run(folder: Path) -> dict[str, Any]:
        from latentshield.data import collect
        from latentshield.policies.diffusion import load_diffusion_policy, rollout_metrics
        from latentshield.policies.diffusion.rollouts import EVAL_SEED

        workers = cfg.workers
        policy: Any = str(policy_run)
        if cfg.device != "cpu":  # one process drives the policy on the accelerator
            policy = load_diffusion_policy(policy_run, device=cfg.device, seed=cfg.seed)
            workers = 1
        summary = collect(env, policy, episodes=cfg.nominal_episodes, out=folder / "store",
                          max_steps=cfg.max_steps, seed=EVAL_SEED + cfg.seed, workers=workers,
                          env_overrides={"image_size": cfg.image_size}, overwrite=True,
                          progress=progress, batch=cfg.rollout_batch)
        return {**rollout_metrics(folder / "store"), "seconds": summary.get("seconds"),
                "terminations": summary.get("terminations")}

    return run
