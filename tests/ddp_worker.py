"""Run by tests/test_worldmodel.py under torchrun: train a few DDP steps on fixed windows.

argv: STORE OUT_DIR STEPS [DEVICE]. DEVICE (default cpu) is passed as given, e.g. ``cuda``,
which each rank turns into its own ``cuda:LOCAL_RANK``. Rank r trains on windows drawn with
seed 100 + r; rank 0 writes the final parameters to OUT_DIR/model.safetensors (through the
normal trainer).
"""

import sys

from latentshield.data import EpisodeStore, WindowSampler
from latentshield.worldmodels.rssm import RSSMConfig
from latentshield.worldmodels.train import BATCH_KEYS, train_world_model


def fixed_windows(store_path, seed, batch_size, length, steps):
    store = EpisodeStore.open(store_path)
    sampler = WindowSampler(store, batch_size, length, seed=seed, keys=BATCH_KEYS)
    return [sampler.sample() for _ in range(steps)]


def ddp_config(steps):
    return RSSMConfig.tiny(steps=steps, sample_latent=False, checkpoint_every=1000)


if __name__ == "__main__":
    import os

    store_path, out, steps = sys.argv[1], sys.argv[2], int(sys.argv[3])
    rank = int(os.environ["RANK"])
    cfg = ddp_config(steps)
    windows = fixed_windows(store_path, 100 + rank, cfg.batch_size, cfg.seq_len, steps)
    device = sys.argv[4] if len(sys.argv) > 4 else "cpu"
    train_world_model(store_path, out, cfg, batches=iter(windows), device=device)
