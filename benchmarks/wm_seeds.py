"""World-model reliability over seeds (issue 14 point 2): one table row per seed, as JSON.

Trains the demo's world model (`latentshield.demo.stages.training.wm_config`: the preset, the
store's sizes, the demo's precision rule) once per seed on one store, image-only unless
``--aux-state``. Training runs in chunks of ``--every`` steps (``train_world_model(stop_after=…,
resume=True)``, which continues where it stopped: the tiny preset's weights end within 6e-8 of an
uninterrupted run's); after each chunk the latest
checkpoint is scored on fixed held-out windows. Per seed:

* ``escape_step``: the first evaluated step (counting the autoencoder pre-training steps, which
  run before the first chunk) whose held-out reconstruction MSE is below ``--escape`` (½) × the
  *empty-arena plateau*, the MSE of drawing every held-out frame as the per-pixel median frame
  of the held-out windows (a decoder that draws the arena and no car); null if never;
* the held-out reconstruction MSE after each chunk (``curve``);
* at the end, `evaluate_world_model` as the demo's wm stage calls it (`wm_eval_settings`): the
  held-out probe R² of x and y, recon MSE, open-loop MSE at 1 / 8 / 16 steps (1 / 4 in tiny);
* the wall time of training (evaluations excluded) and of the whole row, and the commit.

    python benchmarks/wm_seeds.py --data runs/demo/anysafe/collect/store --seeds 0,1,2 \\
        --work runs/wm-seeds/anysafe --threads 1
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
from pathlib import Path

import numpy as np
import torch

from latentshield.data import EpisodeStore
from latentshield.data.split import DataSplit
from latentshield.demo import DemoConfig
from latentshield.demo.stages.training import wm_config, wm_eval_settings
from latentshield.worldmodels.evaluate import _windows, evaluate_world_model, posterior_features
from latentshield.worldmodels.registry import load_world_model
from latentshield.worldmodels.train import train_world_model


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def heldout_recon_mse(run: Path, windows: dict, device: str) -> float:
    model = load_world_model(run, device)
    feats = posterior_features(model, windows)
    with torch.no_grad():
        recon = model.decode(feats.to(model.device))["image"].cpu().numpy()
    return float(((recon - windows["image"].astype(np.float32) / 255.0) ** 2).mean())


def one_seed(store_path: Path, out: Path, cfg: DemoConfig, seed: int, every: int,
             escape: float, windows: dict, plateau: float) -> dict:
    with EpisodeStore.open(store_path) as store:
        config = wm_config(cfg.replace(seed=seed), store_path)
    start = time.perf_counter()
    train_s, done, curve, escape_step = 0.0, 0, [], None
    while done < config.steps:
        done = min(config.steps, done + every)
        t = time.perf_counter()
        train_world_model(store_path, out, config, resume=done > every, stop_after=done,
                          device=cfg.device)
        train_s += time.perf_counter() - t
        mse = heldout_recon_mse(out, windows, cfg.device)
        step = config.ae_pretrain_steps + done
        curve.append([step, mse])
        if escape_step is None and mse < escape * plateau:
            escape_step = step
    with EpisodeStore.open(store_path) as store:
        split = DataSplit.of(len(store), config.holdout_fraction)
        metrics = evaluate_world_model(
            load_world_model(out, cfg.device), store, train_episodes=split.train,
            heldout_episodes=split.heldout, seed=cfg.seed, **wm_eval_settings(cfg))
    r2 = metrics["probe_r2"]
    return {"seed": seed, "escape_step": escape_step,
            "probe_r2_x": r2["x"], "probe_r2_y": r2["y"], "recon_mse": metrics["recon_mse"],
            "open_loop_mse": metrics["open_loop_mse"], "train_seconds": round(train_s, 1),
            "seconds": round(time.perf_counter() - start, 1),
            "steps": config.total_steps, "aux_key": config.aux_key, "amp": config.amp,
            "curve": curve}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="an episode store")
    ap.add_argument("--work", type=Path, required=True, help="folder for the runs (one a seed)")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--preset", default="quick", help="the demo preset whose wm config is used")
    ap.add_argument("--aux-state", action="store_true",
                    help="decode the simulator state as an auxiliary target (not image-only)")
    ap.add_argument("--every", type=int, default=500, help="steps between held-out scores")
    ap.add_argument("--escape", type=float, default=0.5, help="fraction of the plateau")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    cfg = DemoConfig.preset_named(args.preset, wm_aux_state=args.aux_state, device=args.device)
    with EpisodeStore.open(args.data) as store:
        config = wm_config(cfg, args.data)
        split = DataSplit.of(len(store), config.holdout_fraction)
        ev = wm_eval_settings(cfg)
        windows = _windows(store, split.heldout, ev["n_windows"], ev["probe_length"], 0,
                           ("image", "proprio", "action", "is_first", "state"))
    frames = windows["image"].astype(np.float32) / 255.0
    plateau = float(((frames - np.median(frames.reshape(-1, *frames.shape[2:]), 0)) ** 2)
                    .mean())
    rows = []
    for seed in (int(s) for s in args.seeds.split(",")):
        out = args.work / f"seed{seed}"
        if (out / "seed.json").is_file():  # finished earlier: reuse
            rows.append(json.loads((out / "seed.json").read_text()))
            continue
        if out.exists():
            raise SystemExit(f"{out} holds an unfinished run: delete it to start the seed again")
        row = one_seed(args.data, out, cfg, seed, args.every, args.escape, windows, plateau)
        row["commit"] = _commit()
        (out / "seed.json").write_text(json.dumps(row, indent=1))
        rows.append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "curve"}), flush=True)
    print(json.dumps({"data": str(args.data), "preset": args.preset,
                      "image_only": not args.aux_state, "plateau_mse": plateau,
                      "escape_threshold": args.escape * plateau, "every": args.every,
                      "threads": args.threads, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
