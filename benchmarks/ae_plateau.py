"""The world model's reconstruction plateau, isolated: a plain autoencoder; prints one JSON object.

The quick RSSM sits for thousands of steps (sometimes for good) at the "empty arena" loss: the
decoder draws the background and no car. This script trains only the RSSM's image encoder and
decoder (`ConvEncoder` → Linear to `--latent` dims → `ConvDecoder`; no recurrence, no KL, no
sampling) on single frames of an episode store with the same summed squared error, so a
candidate fix can be tried in minutes. It reports the loss curve, the plateau level (the
loss of predicting the per-pixel median frame) and the first step whose loss falls below
`--escape` × that level (null if none).

    python benchmarks/ae_plateau.py --data STORE [--steps 600] [--batch 256] [--lr 1e-3]
        [--depth 16] [--latent 32] [--threads 1] [--seed 0]

Measured (dubins-anysafe, 4,000 random episodes at 64², depth 16, batch 256, lr 1e-3, one
thread, 2026-12-13): loss 37–38 at step 600 against a plateau of 39.5, no escape; the same
with lr 3e-4, depth 32 or no LayerNorm; `--steps 2400` with seeds 0 and 1 (19 min each): loss
36.7–37.4 throughout, no escape, while the RSSM on the same kind of data escapes in some runs
between steps 1,250 and 2,800.

The escape is bound by the number of updates, not by the frames seen (dubins-gap, the quick
demo's 2,000 random episodes, one thread, seed 0): `--batch 32 --steps 4800` escaped at step
1,247 and reached loss 9.6 against a plateau of 46.9 (268 s); `--batch 256 --lr 3e-3 --steps
600`, the same number of frames, stayed at 45 (243 s).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="episode store (64² or any 4·2^k size)")
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--batch", type=int, default=256, help="frames per step")
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--depth", type=int, default=16, help="CNN depth (quick preset: 16)")
    parser.add_argument("--latent", type=int, default=32)
    parser.add_argument("--episodes", type=int, default=600, help="episodes loaded as frames")
    parser.add_argument("--escape", type=float, default=0.8,
                        help="escape = loss below this fraction of the plateau level")
    parser.add_argument("--log-every", type=int, default=50)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--amp", action="store_true",
                        help="bfloat16 autocast of the encoder and decoder (as the demo's RSSM)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(args.threads)

    import numpy as np
    import torch
    from torch import nn

    from latentshield.data import EpisodeStore
    from latentshield.worldmodels.rssm.networks import ConvDecoder, ConvEncoder

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    with EpisodeStore.open(args.data) as store:
        n = min(args.episodes, len(store))
        frames = np.concatenate([store.episode(i, keys=["image"])["image"] for i in range(n)])
    size = frames.shape[1]
    stages = int(round(np.log2(size / 4)))
    if 4 * 2**stages != size:
        raise SystemExit(f"image size {size} must be 4 times a power of two")

    def to_net(x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(x).float().div(255).sub(0.5).permute(0, 3, 1, 2)

    encoder = ConvEncoder(stages, args.depth)
    to_latent = nn.Linear(encoder.out_channels * 16, args.latent)
    decoder = ConvDecoder(args.latent, stages, args.depth, 4)
    params = [*encoder.parameters(), *to_latent.parameters(), *decoder.parameters()]
    opt = torch.optim.Adam(params, args.lr)
    rng = np.random.default_rng(args.seed)
    probe = to_net(frames[rng.integers(0, len(frames), 512)])
    plateau = float((probe.median(0, keepdim=True).values - probe).square().sum((1, 2, 3))
                    .mean())
    curve, escaped = [], None
    start = time.perf_counter()
    for step in range(1, args.steps + 1):
        x = to_net(frames[rng.integers(0, len(frames), args.batch)])
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.amp):
            pred = decoder(to_latent(encoder(x)))
        loss = (pred.float() - x).square().sum((1, 2, 3)).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        value = float(loss.detach())
        if escaped is None and value < args.escape * plateau:
            escaped = step
        if step % args.log_every == 0:
            curve.append({"step": step, "loss": round(value, 3)})
    json.dump({"benchmark": "ae_plateau", "data": args.data, "frames": int(len(frames)),
               "image_size": int(size), "depth": args.depth, "latent": args.latent,
               "batch": args.batch, "lr": args.lr, "amp": args.amp, "steps": args.steps,
               "seed": args.seed,
               "threads": args.threads, "plateau_loss": round(plateau, 3),
               "escape_fraction": args.escape, "escape_step": escaped, "curve": curve,
               "seconds": round(time.perf_counter() - start, 1)}, sys.stdout)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
