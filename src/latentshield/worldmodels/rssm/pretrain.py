"""Autoencoder pre-training of the RSSM's image encoder and decoder.

On small-object scenes (the Dubins car is ~1 % of a 64² frame) the RSSM can sit for thousands of
steps, sometimes for good, on a reconstruction plateau: the decoder draws the static scene and
the goal but no car, and the posterior has no reason to carry the car's position. A plain
autoencoder with the same networks, trained on single frames in small batches, leaves that
plateau within ~2,500 steps (``benchmarks/ae_plateau.py``). Pre-training does exactly that
before the RSSM's own training: the encoder, then a temporary linear code of the RSSM's feature
size, then the decoder, on batches of independent frames with the summed squared error of the
RSSM's image loss. The code layer is thrown away; the RSSM starts from an encoder that locates
the car and a decoder that can draw it, and only has to learn to put the car's position into
its latent state.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import torch
from torch import nn

#: a pixel is foreground when its target differs from the background by more than this
FOREGROUND_THRESHOLD = 0.1


def pretrain_autoencoder(model, frames: Iterator[torch.Tensor], steps: int, *, lr: float,
                         amp: bool = False, background: torch.Tensor | None = None,
                         foreground_weight: float = 1.0,
                         log: Callable[[int, float], None] | None = None,
                         progress: Callable[[int], None] | None = None) -> float:
    """Train ``model.encoder`` and ``model.image_decoder`` as an autoencoder for `steps` steps.

    `frames` yields uint8 image batches (N, S, S, 3). With a `background` frame (S, S, 3) uint8
    (e.g. the per-pixel median of the data) the squared error of every pixel whose target
    differs from it by more than `FOREGROUND_THRESHOLD` (summed over channels, in [0, 1] units)
    is multiplied by `foreground_weight` in the gradient. `log(step, loss)` is called every 50
    steps and at the end; `progress(1)` after every step. Returns the last batch's unweighted
    loss (summed squared error per frame, the RSSM's ``image_loss`` scale).
    """
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be a positive integer, got {steps!r}")
    if not foreground_weight >= 1:
        raise ValueError(f"foreground_weight must be >= 1, got {foreground_weight!r}")
    device = model.device
    bg = None if background is None else model._image_to_net(background[None])
    code = nn.Linear(model.encoder.out_channels * model.config.cnn_minres ** 2,
                     model.feature_dim).to(device)
    params = [*model.encoder.parameters(), *model.image_decoder.parameters(),
              *code.parameters()]
    optimizer = torch.optim.Adam(params, lr=lr, eps=model.config.adam_eps)
    encoder, decoder = model._nets["encoder"], model._nets["decoder"]
    value = float("nan")
    for step in range(1, steps + 1):
        x = model._image_to_net(next(frames))
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
            pred = decoder(code(encoder(x)), model.config.channels_last)
        err = (pred.float() - x).square()
        loss = err.sum((1, 2, 3)).mean()
        if bg is not None and foreground_weight != 1:
            fg = (x - bg).abs().sum(1, keepdim=True) > FOREGROUND_THRESHOLD
            objective = (err * (1 + (foreground_weight - 1) * fg)).sum((1, 2, 3)).mean()
        else:
            objective = loss
        optimizer.zero_grad(set_to_none=True)
        objective.backward()
        torch.nn.utils.clip_grad_norm_(params, model.config.grad_clip)
        optimizer.step()
        value = float(loss.detach())
        if log is not None and (step % 50 == 0 or step == steps):
            log(step, value)
        if progress is not None:
            progress(1)
    return value
