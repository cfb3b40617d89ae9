"""CLI commands of the data stage: ``render``, ``collect``, ``merge-data``, ``check-store``,
``import-lerobot`` and ``export-lerobot``.

* ``render``: one frame of a benchmark at a given state, as a PNG.
* ``collect``: episodes of a benchmark into an episode store (`latentshield.data.collect`).
* ``merge-data``: episode stores of one benchmark into one (`latentshield.data.merge_stores`).
* ``check-store``: every chunk of a store read and checked; exit 1 when any is damaged.
* ``import-lerobot`` / ``export-lerobot``: a LeRobot v3.0 dataset into a store and back
  (`latentshield.data.lerobot`, the ``[lerobot]`` extra).
"""

from __future__ import annotations

from pathlib import Path

import click

from latentshield.commands import common

__all__ = ["COMMANDS", "check_store", "collect", "export_lerobot", "import_lerobot",
           "merge_data", "render"]

STORE_OUT_HELP = "Store directory to create."


@click.command()
@common.env_option
@click.option("--state", required=True, help="Car state 'x,y,theta' (metres, radians).")
@click.option("--out", type=common.OUT_FILE, required=True, help="PNG file to write.")
@click.option("--size", type=int, default=None, help="Image side in pixels (default: the spec's).")
@click.option("--goal-y", type=float, default=None,
              help="Goal y for benchmarks with a goal (default: the middle of its range).")
@common.constraint_option
def render(env_name: str, state: str, out: Path, size: int | None, goal_y: float | None,
           constraint: str | None) -> None:
    """Render one frame of a benchmark at a given state to a PNG."""
    import matplotlib.image
    import numpy as np

    from latentshield import benchmarks

    common.check_image_path(out)
    common.check_constraint(env_name, constraint)
    spec = common.benchmark_spec(env_name, common.env_overrides(size, constraint))
    bench = benchmarks.get(env_name)
    s = np.array(common.parse_floats(state, len(bench.state_names), "--state"))
    common.check_file_out(out)
    goal = bench.default_goal(spec)  # (2,) or None: no goal is drawn
    if goal is not None and goal_y is not None:
        goal[1] = goal_y
    image = bench.render(spec, s[None], None if goal is None else goal[None])[0]
    out.parent.mkdir(parents=True, exist_ok=True)
    matplotlib.image.imsave(out, image)
    common.echo_json({"out": str(out), "shape": list(image.shape), "env": spec.name})


@click.command()
@common.env_option
@click.option("--policy", default="random", show_default=True,
              help="Data-collection policy: random (i.i.d. uniform actions), random_held "
                   "(each uniform draw held for 1-16 steps), mppi (dubins-gap), pusht_demo "
                   "(pusht-*), or the path of a trained diffusion-policy run or one of its "
                   "checkpoints.")
@click.option("--episodes", type=click.IntRange(min=1), required=True,
              help="Number of episodes in the finished store.")
@common.max_steps_option
@click.option("--out", type=common.OUT_DIR, required=True, help=STORE_OUT_HELP)
@common.seed_option(help="Collection seed; episode i depends only on (seed, i).")
@click.option("--workers", type=click.IntRange(min=0), default=1, show_default=True,
              help="Simulation processes (0: one per CPU core); the store is the same for any.")
@click.option("--size", type=click.IntRange(min=8), default=None,
              help="Image side in pixels (default: the spec's).")
@common.constraint_option
@common.batch_option
@common.overwrite_option
@click.option("--resume", is_flag=True,
              help="Extend an interrupted collection at --out (same env, policy and seed).")
@common.maps_errors(TypeError, key_hint="--env/--policy")
def collect(env_name: str, policy: str, episodes: int, max_steps: int | None, out: Path,
            seed: int, workers: int, size: int | None, constraint: str | None, batch: int,
            overwrite: bool, resume: bool) -> None:
    """Collect episodes of a benchmark into a chunked, compressed episode store."""
    import os

    from latentshield.data import EpisodeStore
    from latentshield.data import collect as collect_episodes
    from latentshield.outputs import STORE

    common.check_constraint(env_name, constraint)
    common.check_out(out, STORE)
    overrides = common.env_overrides(size, constraint)
    workers = workers or os.cpu_count() or 1
    done = 0
    if resume and out.is_dir() and any(out.iterdir()):
        with EpisodeStore.open(out) as existing:
            done = min(len(existing), episodes)
    with common.progress_bar(episodes, "collect", "episode") as update:
        if done:
            update(done)
        summary = collect_episodes(
            env_name, policy, episodes=episodes, out=out, max_steps=max_steps, seed=seed,
            workers=workers, env_overrides=overrides, progress=update, overwrite=overwrite,
            resume=resume, batch=batch,
        )
    common.echo_json(summary)


@click.command("merge-data")
@click.argument("sources", nargs=-1, required=True, type=common.RUN_DIR)
@click.option("--out", type=common.OUT_DIR, required=True, help=STORE_OUT_HELP)
@common.seed_option(help="Seed of the episode shuffle.")
@click.option("--no-shuffle", is_flag=True, help="Keep the sources' order (no shuffle).")
@common.overwrite_option
@common.maps_errors()
def merge_data(sources: tuple[Path, ...], out: Path, seed: int, no_shuffle: bool,
               overwrite: bool) -> None:
    """Merge episode stores of one benchmark (e.g. random + nominal + checkpoint rollouts)."""
    from latentshield.data import EpisodeStore, merge_stores
    from latentshield.outputs import STORE

    common.check_out(out, STORE)
    total = 0
    for path in sources:
        with EpisodeStore.open(path) as store:
            total += len(store)
    with common.progress_bar(total, "merge", "episode") as update:
        summary = merge_stores(list(sources), out, shuffle=not no_shuffle, seed=seed,
                               overwrite=overwrite, progress=update)
    common.echo_json(summary)


@click.command("check-store")
@click.argument("store", type=common.RUN_DIR)
@common.maps_errors()
def check_store(store: Path) -> None:
    """Read every chunk of an episode store and report the damaged episodes (exit 1 if any)."""
    from latentshield.data import EpisodeStore

    with EpisodeStore.open(store, check_chunks=False) as s:
        n_chunks = sum(-(-s.total_steps // s.chunk_steps(k)) for k in s.keys)
        with common.progress_bar(n_chunks, "check-store", "chunk") as update:
            damage = s.verify(progress=update)
        summary = {
            "store": str(store), "format_version": s.format_version,
            "checksums": s.has_checksums, "episodes": len(s), "steps": s.total_steps,
            "chunks_checked": n_chunks,
            "damaged_episodes": sorted({e for d in damage for e in d.episodes}),
            "damaged_chunks": [d.to_dict() for d in damage], "ok": not damage}
        if not s.has_checksums:
            summary["note"] = (f"format version {s.format_version}: this store carries no "
                               "checksums, so only missing or undecodable chunks are "
                               "detected (merge-data rewrites it with checksums)")
    common.echo_json(summary)
    if damage:
        raise SystemExit(1)


@click.command("import-lerobot")
@click.argument("source", type=common.RUN_DIR)
@click.option("--image-key", required=True,
              help="Image or video feature to store as the image, e.g. observation.images.top.")
@click.option("--failure-key", default=None,
              help="Bool/int column labelling failure frames (non-zero: failure).")
@click.option("--failure-fn", default=None,
              help="MODULE:FN called per episode with its columns {feature: (T, ...) array}, "
                   "returning (T,) failure bools (instead of --failure-key).")
@click.option("--proprio-key", default=None,
              help="Feature stored as proprio (default: observation.state if present, else "
                   "one zero column).")
@click.option("--state-key", default=None,
              help="Feature stored as the privileged state (default: "
                   "observation.environment_state if present, else the proprio).")
@click.option("--image-size", type=click.IntRange(min=8), default=None,
              help="Centre-crop frames to a square and resize to this side (default: frames "
                   "must be square and keep their size).")
@click.option("--normalize-actions", is_flag=True,
              help="Map each action dimension's [min, max] onto [-1, 1] (export undoes it); "
                   "without it, actions outside [-1, 1] are refused.")
@click.option("--out", type=common.OUT_DIR, required=True, help=STORE_OUT_HELP)
@common.overwrite_option
@common.maps_errors(ImportError)
def import_lerobot(source: Path, image_key: str, failure_key: str | None,
                   failure_fn: str | None, proprio_key: str | None, state_key: str | None,
                   image_size: int | None, normalize_actions: bool, out: Path,
                   overwrite: bool) -> None:
    """Import a LeRobot v3.0 dataset (SOURCE folder) into an episode store.

    LeRobot's row t holds (o_t, a_t); the store's holds o_t with a_(t-1), so each episode's
    last action is dropped.
    """
    from latentshield.data.lerobot import import_lerobot as run_import
    from latentshield.data.lerobot import read_info
    from latentshield.outputs import STORE

    if (failure_key is None) == (failure_fn is None):
        raise click.UsageError("give exactly one of --failure-key and --failure-fn")
    common.check_out(out, STORE)
    total = read_info(source).get("total_episodes")
    with common.progress_bar(total, "import-lerobot", "episode") as update:
        summary = run_import(source, out, image_key=image_key, failure_key=failure_key,
                             failure_fn=failure_fn, proprio_key=proprio_key,
                             state_key=state_key, image_size=image_size,
                             normalize_actions=normalize_actions, overwrite=overwrite,
                             progress=update)
    common.echo_json(summary)


@click.command("export-lerobot")
@click.argument("store", type=common.RUN_DIR)
@click.option("--out", type=common.OUT_DIR, required=True,
              help="Dataset folder to create (new or empty).")
@click.option("--fps", type=click.IntRange(min=1), default=None,
              help="Frames per second (default: the imported dataset's, else 1/dt of the "
                   "store's benchmark, else 10).")
@click.option("--task", default=None, help="Task string of every episode (default: the "
                                           "benchmark's name).")
@click.option("--robot-type", default=None, help="info.json robot_type.")
@click.option("--image-key", default="observation.image", show_default=True,
              help="Feature name of the images (stored as lossless PNG).")
@common.maps_errors(ImportError)
def export_lerobot(store: Path, out: Path, fps: int | None, task: str | None,
                   robot_type: str | None, image_key: str) -> None:
    """Export an episode store as a LeRobot v3.0 dataset (PNG image features).

    LeRobot's action[t] is the store's action[t+1]; each episode's last action, which the
    store does not hold, repeats the one before it.
    """
    from latentshield.data import EpisodeStore
    from latentshield.data.lerobot import export_lerobot as run_export

    with EpisodeStore.open(store) as s:
        total = len(s)
    with common.progress_bar(total, "export-lerobot", "episode") as update:
        summary = run_export(store, out, fps=fps, task=task, robot_type=robot_type,
                             image_key=image_key, progress=update)
    common.echo_json(summary)


COMMANDS = (render, collect, merge_data, check_store, import_lerobot, export_lerobot)
