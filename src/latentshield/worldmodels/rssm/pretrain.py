"""Autoencoder pre-training of the RSSM's image encoder, posterior head and image decoder.

On small-object scenes (the Dubins car is ~1 % of a 64² frame) the RSSM can stall on a
reconstruction plateau: the decoder draws the static scene and the goal but no car, and the
posterior has no reason to carry the car's position. An autoencoder of the same networks on
single frames in small batches leaves it (``benchmarks/ae_plateau.py``). Pre-training runs one
before the RSSM's own training, through the RSSM's own first-step path: frame → embedding
(CNN + proprio MLP) → posterior mean from the initial deterministic state → features
[h_0 | mean] → image decoder, on batches of independent frames with the RSSM's summed squared
image error (optionally with foreground pixels weighted up). The RSSM then starts from an
encoder that locates the car, a posterior whose stochastic state carries it and a decoder that
draws it from there. (The first step of a training window differs only in its deterministic
state: there h is one GRU step from h_0, not h_0 itself.)
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import torch

from latentshield.worldmodels.rssm.networks import gaussian_stats

#: a pixel is foreground when its target differs from the background by more than this
FOREGROUND_THRESHOLD = 0.1


def pretrain_autoencoder(model, frames: Iterator[dict[str, torch.Tensor]], steps: int, *,
                         lr: float, amp: bool = False, background: torch.Tensor | None = None,
                         foreground_weight: float = 1.0,
                         log: Callable[[int, float], None] | None = None,
                         progress: Callable[[int], None] | None = None) -> float:
    """Train the RSSM `model`'s first-step path as an autoencoder for `steps` steps.

    `frames` yields batches {"image": uint8 (N, S, S, 3), "proprio": (N, P)}. Trained: the
    image and proprio encoders, the posterior head and the image decoder; nothing else changes.
    With a `background` frame (S, S, 3) uint8 (e.g. the per-pixel median of the data) the
    squared error of every pixel whose target differs from it by more than
    `FOREGROUND_THRESHOLD` (summed over channels, in [0, 1] units) is multiplied by
    `foreground_weight` in the gradient. `log(step, loss)` is called every 50 steps and at the
    end; `progress(1)` after every step. Returns the last batch's unweighted loss (summed squared
    error per frame, the RSSM's ``image_loss`` scale).
    """
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be a positive integer, got {steps!r}")
    if not foreground_weight >= 1:
        raise ValueError(f"foreground_weight must be >= 1, got {foreground_weight!r}")
    device, c = model.device, model.config
    bg = None if background is None else model._image_to_net(background[None])
    params = [p for m in (model.encoder, model.proprio_encoder, model.post_head,
                          model.image_decoder) for p in m.parameters()]
    optimizer = torch.optim.Adam(params, lr=lr, eps=c.adam_eps)
    decoder = model._nets["decoder"]
    value = float("nan")
    for step in range(1, steps + 1):
        batch = next(frames)
        image = batch["image"]
        x = model._image_to_net(image)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
            embed = model.embed({"image": image, "proprio": batch["proprio"]})
            deter = model.initial(image.shape[0])["deter"]
            mean, _ = gaussian_stats(model.post_head(torch.cat([deter, embed], -1)), c.min_std)
            pred = decoder(model.features({"deter": deter, "stoch": mean}), c.channels_last)
        err = (pred.float() - x).square()
        loss = err.sum((1, 2, 3)).mean()
        if bg is not None and foreground_weight != 1:
            fg = (x - bg).abs().sum(1, keepdim=True) > FOREGROUND_THRESHOLD
            objective = (err * (1 + (foreground_weight - 1) * fg)).sum((1, 2, 3)).mean()
        else:
            objective = loss
        optimizer.zero_grad(set_to_none=True)
        objective.backward()
        torch.nn.utils.clip_grad_norm_(params, c.grad_clip)
        optimizer.step()
        value = float(loss.detach())
        if log is not None and (step % 50 == 0 or step == steps):
            log(step, value)
        if progress is not None:
            progress(1)
    return value
