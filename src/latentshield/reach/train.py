"""Reachability learning in a world model's imagination: DDPG with nominal/safety data mixing.

Every iteration (`ValueConfig` names the sizes):

1. resets ``num_envs`` imagined episodes from real windows of ``context`` frames of the world
   model's training store (its training split), and draws each episode's constraint (anysafe
   eq. 7: the posterior features of a random dataset frame) when the run is conditioned;
2. drives each episode for ``horizon`` prior steps either with the nominal policy (probability
   ``mix``; its action chunk from the real reset observation, executed open loop, latent-cbf
   §9.3) or with the exploring actor (Gaussian noise ``exploration_std``);
3. stores transitions (z, a, ℓ(z), z′, a′[, c]) where a′ is the *same* policy's next action
   (the nominal chunk's next action, or the exploring actor's action at z′), each with a
   ``nominal`` flag (True when the nominal policy drove its episode);
4. does ``updates_per_iter`` DDPG updates (once ``warmup_transitions`` are stored) on the avoid
   target y = (1 − γ)ℓ + γ·min{ℓ, Q̄(z′, a′)} with γ from the run's `GammaSchedule`.

The bootstrap action a′ of the target follows ``ValueConfig.bootstrap``: ``"actor"`` (default:
the target actor's π̄(z′[, c]) for every transition), ``"paper"`` (latent-cbf-paper eq. 7 and
§5) or ``"stored"``; `latentshield.reach.ddpg` describes each, and why "actor" is the default.
The end of an imagined episode is a time limit, not a termination: transitions always
bootstrap.

Margins: an unconditioned margin (classifier, gp), a similarity margin with one fixed
constraint embedding (``fixed_constraint``: the car rendered at a position), or a similarity
margin conditioned on each episode's constraint (``conditioned=True``).

Checkpoints (``RUN/checkpoints/step_N``) hold the networks, their targets, both optimizers, the
replay buffer and every RNG state, so ``resume=True`` continues exactly where a run stopped. A
checkpoint written before replay rows carried the ``nominal`` flag resumes with every row
flagged as a safety transition, which is exact for ``bootstrap="stored"`` or ``"actor"`` and
for runs without nominal mixing; with ``"paper"`` and nominal mixing it is refused (its nominal
rows cannot be told apart).
"""

from __future__ import annotations

import json
import math
import shutil
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from latentshield import benchmarks
from latentshield.checkpoint import (
    OptimizerGroup,
    list_checkpoints,
    load_checkpoint,
    read_checkpoint_file,
    remove_partial_checkpoints,
    save_checkpoint,
)
from latentshield.data import EpisodeStore
from latentshield.logger import JsonlLogger, MultiLogger, ScalarLogger, TensorBoardLogger
from latentshield.margins.encode import encode_states
from latentshield.margins.projector import SimilarityMargin, nominal_delta
from latentshield.margins.run import load_margin, read_margin_config
from latentshield.margins.train import Progress, store_spec, world_model_store
from latentshield.reach.buffer import ReplayBuffer
from latentshield.reach.config import ValueConfig
from latentshield.reach.constraints import ConstraintSampler
from latentshield.reach.ddpg import DDPG
from latentshield.reach.imagination import ImaginationEnv
from latentshield.reach.nominal import ChunkNominal, extend_chunk
from latentshield.reach.run import (
    RUN_FORMAT,
    RUN_VERSION,
    check_resume_upstreams,
    networks,
    save_value_run,
)


def fixed_constraint_embedding(world_model, spec, position: Sequence[float], *,
                               history: int = 4, theta: float = 0.0) -> torch.Tensor:
    """Features (1, F) of the car rendered at `position` (x, y) — a constraint image."""
    x, y = (float(v) for v in position)
    states = benchmarks.get(spec).states_at(spec, np.array([[x, y]]), theta)
    return encode_states(world_model, spec, states, history=history)


def train_value(
    world_model: str | Path,
    margin: str | Path,
    out: str | Path,
    config: ValueConfig,
    *,
    nominal: ChunkNominal | None = None,
    nominal_name: str = "none",
    conditioned: bool = False,
    fixed_constraint: Sequence[float] | None = None,
    exclude_constraints: Sequence[Sequence[float]] | None = None,
    exclude_radius: float = 0.0,
    margin_delta: float | None = None,
    data: str | Path | None = None,
    device: str | torch.device = "cpu",
    resume: bool = False,
    tensorboard: bool = False,
    stop_after: int | None = None,
    progress: Progress = None,
    extra_loggers: Sequence[ScalarLogger] = (),
) -> Path:
    """Learn a safety critic and actor for the world-model run `world_model` and the margin run
    `margin`; write the value run `out` (see `latentshield.reach.run`) and return its path.

    `exclude_constraints` (positions (x, y), the benchmark's unit) with `exclude_radius`: a
    conditioned run never trains on a constraint frame whose position lies within the radius
    of one of them (`ConstraintSampler`), so it can be evaluated there on constraints it has
    not seen; recorded as ``excluded_constraints`` in the run's config.

    `margin_delta` is the similarity margin's threshold δ (default: the nominal δ of the
    benchmark's constraint radius, `margins.projector.nominal_delta`). `stop_after` stops after
    that many updates with a checkpoint (for tests of resume). `progress(n)` counts updates.
    `extra_loggers` (e.g. a `WandbLogger`) also receive the scalars; the caller closes them.
    """
    from latentshield.provenance import upstream
    from latentshield.worldmodels.registry import load_world_model
    from latentshield.worldmodels.train import DataSplit

    wm_run, margin_run, out = Path(world_model), Path(margin), Path(out)
    device = torch.device(device)
    if (out / "config.json").exists() and not resume:
        raise FileExistsError(f"{out} already holds a value run; choose another folder or "
                              "pass resume=True")
    if conditioned and fixed_constraint is not None:
        raise ValueError("a run is either conditioned or has a fixed constraint, not both")
    if config.hindsight > 0 and not conditioned:
        raise ValueError(f"hindsight={config.hindsight} relabels the constraints of a "
                         "conditioned run; this run is not conditioned")
    excluded = pts = None
    radius = 0.0
    if exclude_constraints is not None:
        if not conditioned:
            raise ValueError("exclude_constraints keeps constraint frames out of a conditioned "
                             "run's training; this run is not conditioned")
        pts = np.asarray(exclude_constraints, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or not np.isfinite(pts).all():
            raise ValueError(f"exclude_constraints must be finite (x, y) positions, got "
                             f"{exclude_constraints!r}")
        radius = float(exclude_radius)
        if isinstance(exclude_radius, bool) or not math.isfinite(radius) or radius <= 0:
            raise ValueError(f"exclude_radius must be a positive distance, got "
                             f"{exclude_radius!r}")
        excluded = {"positions": pts.tolist(), "radius": radius}
    margin_cfg = read_margin_config(margin_run)
    wm = load_world_model(wm_run, device)
    store_path, holdout = world_model_store(wm_run)
    store = EpisodeStore.open(Path(data) if data is not None else store_path)
    spec = store_spec(store)
    if margin_cfg["kind"] == "projector":
        if margin_delta is None:
            bench = None if spec is None else benchmarks.get(spec)
            margin_delta = (nominal_delta(0.5) if bench is None else nominal_delta(
                bench.constraint_radius(spec), bench.similarity_unit(spec)))
        if not conditioned and fixed_constraint is None:
            raise ValueError("a similarity (projector) margin needs a constraint: pass "
                             "conditioned=True or a fixed_constraint position")
    else:
        if conditioned or fixed_constraint is not None:
            raise ValueError(f"the {margin_cfg['kind']} margin takes no constraint; "
                             "conditioning needs a projector margin")
        if margin_delta is not None:
            raise ValueError(f"margin_delta (--delta) is the threshold of a similarity "
                             f"(projector) margin; the {margin_cfg['kind']} margin {margin_run} "
                             "has none")
        margin_delta = 0.0
    ell = load_margin(margin_run, device, delta=float(margin_delta), world_model_run=wm_run)
    if int(margin_cfg["feature_dim"]) != wm.feature_dim:
        raise ValueError(f"the margin reads {margin_cfg['feature_dim']}-d features, the world "
                         f"model makes {wm.feature_dim}-d ones")
    if nominal is None and config.mix > 0:
        config = config.replace(mix=0.0)

    fixed_record = None
    margin_c: torch.Tensor | None = None
    if fixed_constraint is not None:
        if spec is None:
            raise ValueError("the store records no benchmark spec to render the constraint")
        margin_c = fixed_constraint_embedding(wm, spec, fixed_constraint).to(device)
        fixed_record = {"position": [float(v) for v in fixed_constraint],
                        "embedding": margin_c[0].cpu().tolist()}

    def margin_fn(features: torch.Tensor, c: torch.Tensor | None) -> torch.Tensor:
        if isinstance(ell, SimilarityMargin):
            return ell(features, margin_c if c is None else c)
        return ell(features, None)

    split = DataSplit.of(len(store), holdout)
    env = ImaginationEnv(wm, margin_fn, store, num_envs=config.num_envs,
                         horizon=config.horizon, context=config.context, episodes=split.train,
                         seed=config.seed)
    constraints = (ConstraintSampler(
        wm, store, split.train, num=config.num_envs, context=config.context,
        seed=config.seed + 1, exclude=pts, exclude_radius=radius,
        hindsight=config.hindsight, hindsight_steps=config.hindsight_steps)
        if conditioned else None)
    F, A = wm.feature_dim, wm.action_dim
    C = F if conditioned else 0
    torch.manual_seed(config.seed)
    ddpg = DDPG(F, A, C, config.ddpg()).to(device)
    buffer = ReplayBuffer(config.replay_size, F, A, C, device=device, seed=config.seed)
    explore_gen = torch.Generator().manual_seed(config.seed + 2)
    mix_rng = np.random.default_rng(config.seed + 3)
    optim = OptimizerGroup(ddpg.actor_opt, ddpg.critic_opt)
    gamma_of = config.gamma_schedule()

    record = {
        "config": config.to_dict(), "feature_dim": F, "action_dim": A, "constraint_dim": C,
        "conditioned": bool(conditioned),
        "world_model": upstream(wm_run),
        "margin": {**upstream(margin_run), "kind": margin_cfg["kind"]},
        "margin_delta": float(margin_delta), "fixed_constraint": fixed_record,
        **({} if excluded is None else {"excluded_constraints": excluded}),
        "nominal": nominal_name if config.mix > 0 else "none",
        "nominal_run": (upstream(nominal_name) if config.mix > 0 and nominal_name != "none"
                        and Path(nominal_name).is_dir() else None),
        "data": {"path": str(Path(store.path).resolve()), "episodes": int(split.train.size)},
        "spec": store.spec,
    }
    if resume:
        check_resume_upstreams(out, record)
    step, transitions, start_seconds = 0, 0, 0.0
    out.mkdir(parents=True, exist_ok=True)
    ckpt_dir = out / "checkpoints"
    if resume:
        ckpts = list_checkpoints(ckpt_dir)  # complete ones; a killed write left step_N.tmp
        remove_partial_checkpoints(ckpt_dir)
        if ckpts:
            state = load_checkpoint(ckpts[-1], model=ddpg, optimizer=optim, device=device)
            extra = state["extra"]
            step, transitions = int(state["step"]), int(extra["transitions"])
            start_seconds = float(extra.get("seconds", 0.0))
            replay = read_checkpoint_file(ckpts[-1], "replay.safetensors")
            if "nominal" not in replay and config.bootstrap == "paper" and config.mix > 0:
                raise ValueError(
                    f"{ckpts[-1]} was written before replay rows carried the 'nominal' flag, so "
                    "bootstrap='paper' cannot tell its nominal transitions from the safety "
                    "policy's; resume it with bootstrap='stored' (the old default) or start a "
                    "new run")
            buffer.load_tensors(replay)
            env.set_state(extra["env_sampler"])
            if constraints is not None:
                constraints.set_state(extra["constraint_sampler"])
            explore_gen.set_state(torch.tensor(extra["explore_generator"], dtype=torch.uint8))
            mix_rng.bit_generator.state = extra["mix_rng"]
    (out / "config.json").write_text(json.dumps(
        {"format": RUN_FORMAT, "version": RUN_VERSION, "partial": True, **record}, indent=2))

    def checkpoint(seconds: float) -> None:
        folder = ckpt_dir / f"step_{step:08d}"
        extra = {"transitions": transitions, "seconds": seconds,
                 "env_sampler": env.get_state(),
                 "constraint_sampler": constraints.get_state() if constraints else None,
                 "explore_generator": explore_gen.get_state().tolist(),
                 "mix_rng": mix_rng.bit_generator.state}
        # the replay buffer goes into the same atomic write as the networks
        save_checkpoint(folder, model=ddpg, optimizer=optim, step=step, extra=extra,
                        files={"replay.safetensors": buffer.tensors()})
        for old in list_checkpoints(ckpt_dir):
            if old != folder:
                shutil.rmtree(old)

    loggers: list[ScalarLogger] = [JsonlLogger(out / "log.jsonl")]
    if tensorboard:
        loggers.append(TensorBoardLogger(out / "tensorboard"))
    logger = MultiLogger(*loggers, borrowed=extra_loggers)
    t0 = time.perf_counter() - start_seconds
    imagined = 0
    imag_seconds = 0.0
    last_ckpt = step
    try:
        if progress is not None and step:
            progress(step)
        while step < config.updates:
            ti = time.perf_counter()
            # the constraints are drawn before the start states are encoded (as they always
            # were), from the start windows where they are hindsight ones
            feats, margins = env.reset(None if constraints is None else (
                lambda starts: constraints.sample(starts).to(device)))
            c = env.constraint
            n = config.num_envs
            use_nom = mix_rng.random(n) < config.mix if nominal is not None else np.zeros(n, bool)
            chunk = None
            if use_nom.any():
                window = {k: v[use_nom] for k, v in env.last_window.items()}
                chunk = torch.from_numpy(extend_chunk(nominal(window), config.horizon + 1)
                                         ).to(device)
            nom_mask = torch.from_numpy(use_nom).to(device)[:, None]

            def act(f: torch.Tensor, t: int, chunk=chunk, nom_mask=nom_mask, c=c) -> torch.Tensor:
                a = ddpg.explore(f, c, generator=explore_gen)
                if chunk is not None:
                    full = torch.zeros_like(a)
                    full[nom_mask[:, 0]] = chunk[:, t]
                    a = torch.where(nom_mask, full, a)
                return a

            a = act(feats, 0)
            for t in range(config.horizon):
                st = env.step(a)
                a_next = act(st.features, t + 1)
                rows = {"features": feats, "action": a, "margin": margins,
                        "next_features": st.features, "next_action": a_next,
                        "done": torch.zeros(n, dtype=torch.bool, device=device),
                        "nominal": nom_mask[:, 0]}
                if C:
                    rows["constraint"] = c
                buffer.add(**rows)
                feats, margins, a = st.features, st.margin, a_next
            transitions += n * config.horizon
            imagined += n * config.horizon
            imag_seconds += time.perf_counter() - ti
            if len(buffer) < config.warmup_transitions:
                continue
            for _ in range(config.updates_per_iter):
                if step >= config.updates:
                    break
                gamma = gamma_of(step)
                scalars = ddpg.update(buffer.sample(config.batch_size), gamma)
                step += 1
                if progress is not None:
                    progress(1)
                if step % config.log_every == 0 or step == config.updates:
                    scalars.update({"value/gamma": gamma, "value/transitions": transitions,
                                    "value/imagined_steps_per_s":
                                        imagined / max(imag_seconds, 1e-9),
                                    "value/nominal_fraction": float(use_nom.mean())})
                    logger.log(step, scalars)
            if step - last_ckpt >= config.checkpoint_every or step >= config.updates or (
                    stop_after is not None and step >= stop_after):
                checkpoint(time.perf_counter() - t0)
                last_ckpt = step
            if stop_after is not None and step >= stop_after:
                return out
    finally:
        logger.close()
    seconds = time.perf_counter() - t0
    record["train"] = {"updates": step, "transitions": transitions, "seconds": seconds,
                       "imagined_steps_per_s": imagined / max(imag_seconds, 1e-9)
                       if imagined else None}
    nets = networks(F, A, C, config.hidden)
    nets["actor"].load_state_dict(ddpg.actor.state_dict())
    nets["critic"].load_state_dict(ddpg.critic.state_dict())
    save_value_run(out, nets, record)
    return out


def imagined_steps_per_second(log_path: str | Path) -> float | None:
    """The last logged imagination throughput of a run's ``log.jsonl`` (None if absent)."""
    value = None
    for line in Path(log_path).read_text().splitlines():
        row = json.loads(line)
        if "value/imagined_steps_per_s" in row:
            value = row["value/imagined_steps_per_s"]
    return None if value is None or not math.isfinite(value) else float(value)


__all__ = ["ConstraintSampler", "fixed_constraint_embedding", "imagined_steps_per_second",
           "train_value"]
