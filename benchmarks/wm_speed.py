"""World-model speed: training steps/s and imagined latent steps/s; prints one JSON object.

Rows: the presets (`quick`, `paper`) and the reference table's configurations of
../shared/design/TARGETS.md (dreamerv3-torch's ``WorldModel._train`` on 2 cores, float32,
continuous 32-d stochastic state, image + 2-d proprio), so that the rates compare one to one.
Each row times full training steps (forward, backward, clip, Adam) on random uint8 windows after
warm-up and reports the median; imagination is `imagine` on a batch of 1,024 latent states.

    python benchmarks/wm_speed.py                       # CPU, all rows
    python benchmarks/wm_speed.py --rows quick,ref-64-d16 --steps 5
    python benchmarks/wm_speed.py --device cuda --amp --channels-last --compile
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from latentshield.worldmodels.rssm import RSSMConfig, RSSMWorldModel

# name: (config overrides on top of the default config, reference seconds/step or None)
REF_MLP = {"mlp_units": 512, "mlp_layers": 5, "hidden": 512}
ROWS = {
    "quick": (RSSMConfig.quick().to_dict(), None),
    "paper": (RSSMConfig.paper().to_dict(), 9.8),
    "ref-128-d32-32x16": ({"image_size": 128, "cnn_depth": 32, "deter": 512, "batch_size": 32,
                           "seq_len": 16, **REF_MLP}, 9.8),
    "ref-128-d32-16x64": ({"image_size": 128, "cnn_depth": 32, "deter": 512, "batch_size": 16,
                           "seq_len": 64, **REF_MLP}, 22.9),
    "ref-64-d32": ({"image_size": 64, "cnn_depth": 32, "deter": 512, "batch_size": 16,
                    "seq_len": 16, **REF_MLP}, 0.87),
    "ref-64-d16": ({"image_size": 64, "cnn_depth": 16, "deter": 256, "batch_size": 16,
                    "seq_len": 16, "mlp_units": 512, "mlp_layers": 5, "hidden": 256}, 0.43),
}
REF_IMAGINE_STEPS_PER_S = 56.0  # dreamerv3-torch, batch 1,024, 2 cores


def _config(overrides: dict, args) -> RSSMConfig:
    base = {k: v for k, v in overrides.items() if k != "preset"}
    base.update(channels_last=args.channels_last, compile=args.compile, amp=args.amp,
                fused_adam=not args.no_fused)
    return RSSMConfig(**base)


def time_training(cfg: RSSMConfig, device: torch.device, steps: int, warmup: int) -> float:
    torch.manual_seed(0)
    model = RSSMWorldModel(cfg).to(device)
    fused = cfg.fused_adam and device.type == "cuda"
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, foreach=not fused, fused=fused or None)
    b, t, s = cfg.batch_size, cfg.seq_len, cfg.image_size
    batch = {
        "image": torch.randint(0, 256, (b, t, s, s, 3), dtype=torch.uint8, device=device),
        "proprio": torch.randn(b, t, cfg.proprio_dim, device=device),
        "action": torch.rand(b, t, cfg.action_dim, device=device) * 2 - 1,
        "is_first": torch.zeros(b, t, dtype=torch.bool, device=device),
    }
    use_amp = cfg.amp
    times = []
    for i in range(warmup + steps):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_amp):
            loss, _ = model.loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


@torch.no_grad()
def time_imagination(cfg: RSSMConfig, device: torch.device, batch: int, steps: int) -> float:
    model = RSSMWorldModel(cfg).to(device).eval()
    state = model.initial(batch)
    action = torch.zeros(batch, cfg.action_dim, device=device)
    amp = torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.amp)
    with amp:
        for _ in range(3):
            state = model.imagine(state, action)
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    with amp:
        for _ in range(steps):
            state = model.imagine(state, action)
    if device.type == "cuda":
        torch.cuda.synchronize()
    return steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", default=",".join(ROWS), help=f"comma-separated of {list(ROWS)}")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--steps", type=int, default=5, help="timed training steps per row")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--imagine-batch", type=int, default=1024)
    ap.add_argument("--imagine-steps", type=int, default=50)
    ap.add_argument("--channels-last", action="store_true")
    ap.add_argument("--compile", action="store_true")
    ap.add_argument("--amp", action="store_true",
                    help="bfloat16 autocast (CUDA, or CPUs with AMX / AVX512-BF16)")
    ap.add_argument("--no-fused", action="store_true", help="plain foreach Adam on CUDA")
    args = ap.parse_args()
    device = torch.device(args.device)
    out = {"benchmark": "world-model speed", "device": str(device),
           "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
           "threads": torch.get_num_threads(), "torch": torch.__version__,
           "switches": {"channels_last": args.channels_last, "compile": args.compile,
                        "amp": args.amp, "fused_adam": not args.no_fused}, "rows": {}}
    for name in args.rows.split(","):
        overrides, ref = ROWS[name]
        cfg = _config(overrides, args)
        sec = time_training(cfg, device, args.steps, args.warmup)
        ims = time_imagination(cfg, device, args.imagine_batch, args.imagine_steps)
        row = {"image": cfg.image_size, "cnn_depth": cfg.cnn_depth, "deter": cfg.deter,
               "batch": f"{cfg.batch_size}x{cfg.seq_len}", "s_per_step": round(sec, 4),
               "steps_per_s": round(1 / sec, 3), "imagine_steps_per_s": round(ims, 1),
               "imagined_transitions_per_s": round(ims * args.imagine_batch)}
        if ref is not None and device.type == "cpu":
            row["reference_s_per_step"] = ref
            row["speedup_vs_reference"] = round(ref / sec, 2)
            row["imagine_speedup_vs_reference"] = round(ims / REF_IMAGINE_STEPS_PER_S, 2)
        out["rows"][name] = row
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
