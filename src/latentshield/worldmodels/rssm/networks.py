"""Building blocks of the RSSM: CNN encoder/decoder, MLPs and a LayerNorm GRU cell.

Images inside the networks are float (N, 3, S, S) in [-0.5, 0.5]; convolutions are stride-2,
kernel-4, padding-1, each followed by a LayerNorm over channels and SiLU, down to
`minres` × `minres` (DreamerV3's layout).
"""

from __future__ import annotations

import torch
from torch import nn


class ChannelLayerNorm(nn.Module):
    """LayerNorm over the channel axis of (N, C, H, W) maps."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


class ConvEncoder(nn.Module):
    """(N, 3, S, S) → (N, out_dim) with depths d, 2d, 4d, … down to minres²."""

    def __init__(self, stages: int, depth: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for i in range(stages):
            c_out = depth * 2**i
            layers += [nn.Conv2d(c_in, c_out, 4, 2, 1, bias=False), ChannelLayerNorm(c_out),
                       nn.SiLU()]
            c_in = c_out
        self.net = nn.Sequential(*layers)
        self.out_channels = c_in

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).flatten(1)


class ConvDecoder(nn.Module):
    """(N, F) → (N, 3, S, S), the mirror image of `ConvEncoder`."""

    def __init__(self, feature_dim: int, stages: int, depth: int, minres: int) -> None:
        super().__init__()
        self.minres = minres
        self.c0 = depth * 2 ** (stages - 1)
        self.fc = nn.Linear(feature_dim, self.c0 * minres * minres)
        layers: list[nn.Module] = []
        c_in = self.c0
        for i in reversed(range(stages)):
            last = i == 0
            c_out = 3 if last else depth * 2 ** (i - 1)
            layers.append(nn.ConvTranspose2d(c_in, c_out, 4, 2, 1, bias=last))
            if not last:
                layers += [ChannelLayerNorm(c_out), nn.SiLU()]
            c_in = c_out
        self.net = nn.Sequential(*layers)

    def forward(self, features: torch.Tensor, channels_last: bool = False) -> torch.Tensor:
        x = self.fc(features).reshape(-1, self.c0, self.minres, self.minres)
        if channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        return self.net(x)


def mlp(in_dim: int, units: int, layers: int, out_dim: int | None = None) -> nn.Sequential:
    """`layers` × (Linear → LayerNorm → SiLU), then an optional Linear to `out_dim`."""
    mods: list[nn.Module] = []
    d = in_dim
    for _ in range(layers):
        mods += [nn.Linear(d, units, bias=False), nn.LayerNorm(units), nn.SiLU()]
        d = units
    if out_dim is not None:
        mods.append(nn.Linear(d, out_dim))
    return nn.Sequential(*mods)


class LayerNormGRUCell(nn.Module):
    """DreamerV3's GRU: one Linear over [input, h] → LayerNorm → reset, candidate, update gates.

    h' = u ⊙ tanh(r ⊙ c) + (1 − u) ⊙ h with u = σ(update − 1), which starts close to keeping h.
    """

    def __init__(self, input_dim: int, hidden: int) -> None:
        super().__init__()
        self.hidden = hidden
        self.linear = nn.Linear(input_dim + hidden, 3 * hidden, bias=False)
        self.norm = nn.LayerNorm(3 * hidden)

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        parts = self.norm(self.linear(torch.cat([x, h], -1)))
        reset, cand, update = parts.split(self.hidden, -1)
        reset = torch.sigmoid(reset)
        cand = torch.tanh(reset * cand)
        update = torch.sigmoid(update - 1.0)
        return update * cand + (1.0 - update) * h


def gaussian_stats(raw: torch.Tensor, min_std: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Split (…, 2S) into a mean and a std = softplus(·) + min_std."""
    mean, std = raw.chunk(2, -1)
    return mean, nn.functional.softplus(std) + min_std


def gaussian_kl(mean_p: torch.Tensor, std_p: torch.Tensor, mean_q: torch.Tensor,
                std_q: torch.Tensor) -> torch.Tensor:
    """KL(N(mean_p, std_p²) ‖ N(mean_q, std_q²)) summed over the last axis."""
    var_ratio = (std_p / std_q) ** 2
    t1 = ((mean_p - mean_q) / std_q) ** 2
    return 0.5 * (var_ratio + t1 - 1.0 - torch.log(var_ratio)).sum(-1)
