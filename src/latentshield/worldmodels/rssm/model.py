"""A Dreamer-style recurrent state-space model with a continuous (Gaussian) stochastic state.

State z_t = [h_t | s_t]: a deterministic GRU state h (``deter``) and a stochastic state s
(``stoch``). Prior: h_t = GRU(h_{t-1}, [s_{t-1}, a_{t-1}]), s_t ~ p(s | h_t). Posterior:
s_t ~ q(s | h_t, e_t) with e_t the embedding of o_t (CNN on the image, MLP on proprio).
Training maximises the reconstruction likelihood of image and proprio with DreamerV3's KL
balancing and free nats. Features are [h | s], F = deter + stoch.
"""

from __future__ import annotations

import torch
from torch import nn

from latentshield.worldmodels.base import LatentState, Observation
from latentshield.worldmodels.rssm.config import BACKEND, RSSMConfig
from latentshield.worldmodels.rssm.networks import (
    ConvDecoder,
    ConvEncoder,
    LayerNormGRUCell,
    gaussian_kl,
    gaussian_stats,
    mlp,
)


class RSSMWorldModel(nn.Module):
    """The RSSM backend of the `WorldModel` protocol (see `worldmodels/base.py` for shapes)."""

    backend = BACKEND

    def __init__(self, config: RSSMConfig) -> None:
        super().__init__()
        c = self.config = config
        self.feature_dim = c.feature_dim
        self.action_dim = c.action_dim
        self.image_size = c.image_size
        self.proprio_dim = c.proprio_dim
        self.encoder = ConvEncoder(c.cnn_stages, c.cnn_depth)
        image_embed = self.encoder.out_channels * c.cnn_minres**2
        self.proprio_encoder = mlp(c.proprio_dim, c.mlp_units, c.mlp_layers)
        proprio_embed = c.mlp_units if c.mlp_layers > 0 else c.proprio_dim
        self.embed_dim = image_embed + proprio_embed
        self.img_in = mlp(c.stoch + c.action_dim, c.hidden, 1)
        self.gru = LayerNormGRUCell(c.hidden, c.deter)
        self.prior_head = mlp(c.deter, c.hidden, 1, 2 * c.stoch)
        self.post_head = mlp(c.deter + self.embed_dim, c.hidden, 1, 2 * c.stoch)
        self.image_decoder = ConvDecoder(c.feature_dim, c.cnn_stages, c.cnn_depth, c.cnn_minres)
        self.proprio_decoder = mlp(c.feature_dim, c.mlp_units, max(c.mlp_layers, 1),
                                   c.proprio_dim)
        self.aux_decoder = (mlp(c.feature_dim, c.mlp_units, max(c.mlp_layers, 1),
                                c.aux_target_dim) if c.aux_dim else None)
        if c.channels_last:
            self.encoder.to(memory_format=torch.channels_last)
            self.image_decoder.to(memory_format=torch.channels_last)
        # Kept in a plain dict so the (possibly compiled) aliases are not registered twice.
        self._nets = {
            "encoder": torch.compile(self.encoder) if c.compile else self.encoder,
            "decoder": torch.compile(self.image_decoder) if c.compile else self.image_decoder,
        }

    # ---------------------------------------------------------------- helpers
    @property
    def device(self) -> torch.device:
        # one small submodule's parameter, not the whole model's (filters ask every call)
        return next(self.gru.parameters()).device

    def _image_to_net(self, image: torch.Tensor) -> torch.Tensor:
        """uint8 (N, S, S, 3) → float (N, 3, S, S) in [-0.5, 0.5]."""
        s = self.image_size
        if image.shape[-3:] != (s, s, 3):
            raise ValueError(f"images must be (..., {s}, {s}, 3), got {tuple(image.shape)}")
        x = image.to(self.device, torch.float32).div_(255.0).sub_(0.5).permute(0, 3, 1, 2)
        return x.contiguous(memory_format=torch.channels_last) if self.config.channels_last \
            else x.contiguous()

    def embed(self, obs: Observation) -> torch.Tensor:
        """Embeddings (..., E) of observations with leading shape (...)."""
        image, proprio = obs["image"], obs["proprio"]
        lead = image.shape[:-3]
        if proprio.shape != (*lead, self.proprio_dim):
            raise ValueError(f"proprio must be {(*lead, self.proprio_dim)}, got "
                             f"{tuple(proprio.shape)}")
        e_img = self._nets["encoder"](self._image_to_net(image.reshape(-1, *image.shape[-3:])))
        e_prop = self.proprio_encoder(proprio.reshape(-1, self.proprio_dim).to(self.device,
                                                                              torch.float32))
        return torch.cat([e_img, e_prop], -1).reshape(*lead, self.embed_dim)

    def initial(self, batch_size: int) -> LatentState:
        c, dev = self.config, self.device
        return {
            "deter": torch.zeros(batch_size, c.deter, device=dev),
            "stoch": torch.zeros(batch_size, c.stoch, device=dev),
            "mean": torch.zeros(batch_size, c.stoch, device=dev),
            "std": torch.ones(batch_size, c.stoch, device=dev),
        }

    def _img_step(self, state: LatentState, action: torch.Tensor, sample: bool) -> LatentState:
        x = self.img_in(torch.cat([state["stoch"], action], -1))
        deter = self.gru(x, state["deter"])
        mean, std = gaussian_stats(self.prior_head(deter), self.config.min_std)
        stoch = mean + std * torch.randn_like(std) if sample else mean
        return {"deter": deter, "stoch": stoch, "mean": mean, "std": std}

    def _obs_step(self, state: LatentState, prev_action: torch.Tensor, embed: torch.Tensor,
                  is_first: torch.Tensor | None, sample: bool) -> tuple[LatentState, LatentState]:
        if is_first is not None:
            keep = (~is_first.to(self.device, torch.bool)).float()[:, None]
            init = self.initial(prev_action.shape[0])
            state = {k: v * keep + init[k] * (1.0 - keep) for k, v in state.items()}
            prev_action = prev_action * keep
        prior = self._img_step(state, prev_action, sample)
        mean, std = gaussian_stats(self.post_head(torch.cat([prior["deter"], embed], -1)),
                                   self.config.min_std)
        stoch = mean + std * torch.randn_like(std) if sample else mean
        post = {"deter": prior["deter"], "stoch": stoch, "mean": mean, "std": std}
        return post, prior

    def _check_action(self, action: torch.Tensor, lead: tuple[int, ...]) -> torch.Tensor:
        if tuple(action.shape) != (*lead, self.action_dim):
            raise ValueError(f"actions must be {(*lead, self.action_dim)}, got "
                             f"{tuple(action.shape)}")
        return action.to(self.device, torch.float32)

    def _posterior_sequence(self, obs: Observation, prev_actions: torch.Tensor,
                            is_first: torch.Tensor, state: LatentState | None, sample: bool
                            ) -> tuple[LatentState, LatentState]:
        image = obs["image"]
        if image.ndim != 5:
            raise ValueError(f"sequence images must be (B, T, S, S, 3), got {tuple(image.shape)}")
        b, t = image.shape[:2]
        prev_actions = self._check_action(prev_actions, (b, t))
        if tuple(is_first.shape) != (b, t):
            raise ValueError(f"is_first must be {(b, t)}, got {tuple(is_first.shape)}")
        embed = self.embed(obs)
        state = self.initial(b) if state is None else state
        posts, priors = [], []
        for k in range(t):
            state, prior = self._obs_step(state, prev_actions[:, k], embed[:, k], is_first[:, k],
                                          sample)
            posts.append(state)
            priors.append(prior)
        stack = lambda seq: {key: torch.stack([s[key] for s in seq], 1) for key in seq[0]}  # noqa: E731
        return stack(posts), stack(priors)

    # ---------------------------------------------------------------- WorldModel protocol
    def observe(self, obs: Observation, prev_actions: torch.Tensor, is_first: torch.Tensor,
                state: LatentState | None = None, sample: bool = False) -> LatentState:
        post, _ = self._posterior_sequence(obs, prev_actions, is_first, state, sample)
        return post

    def step(self, state: LatentState, prev_action: torch.Tensor, obs: Observation,
             is_first: torch.Tensor | None = None, sample: bool = False) -> LatentState:
        b = state["deter"].shape[0]
        prev_action = self._check_action(prev_action, (b,))
        post, _ = self._obs_step(state, prev_action, self.embed(obs), is_first, sample)
        return post

    def imagine(self, state: LatentState, action: torch.Tensor, sample: bool = False
                ) -> LatentState:
        b = state["deter"].shape[0]
        return self._img_step(state, self._check_action(action, (b,)), sample)

    def features(self, state: LatentState) -> torch.Tensor:
        return torch.cat([state["deter"], state["stoch"]], -1)

    def decode(self, features: torch.Tensor) -> dict[str, torch.Tensor]:
        """Features (..., F) → image (..., S, S, 3) float in [0, 1] and proprio (..., P)."""
        lead = features.shape[:-1]
        flat = features.reshape(-1, self.feature_dim)
        img = self._nets["decoder"](flat, self.config.channels_last) + 0.5
        img = img.clamp(0, 1).permute(0, 2, 3, 1).reshape(*lead, self.image_size,
                                                          self.image_size, 3)
        return {"image": img, "proprio": self.proprio_decoder(flat).reshape(*lead, -1)}

    def aux_targets(self, values: torch.Tensor) -> torch.Tensor:
        """Auxiliary array (..., aux_dim) → head targets (..., aux_target_dim): the non-angle
        entries, then (cos, sin) of each of `aux_angle_dims`."""
        c = self.config
        values = values.to(self.device, torch.float32)
        if values.shape[-1] != c.aux_dim:
            raise ValueError(f"auxiliary key {c.aux_key!r} must have {c.aux_dim} entries per "
                             f"step, got shape {tuple(values.shape)}")
        plain = [d for d in range(c.aux_dim) if d not in c.aux_angle_dims]
        angles = values[..., list(c.aux_angle_dims)]
        return torch.cat([values[..., plain], angles.cos(), angles.sin()], -1)

    # ---------------------------------------------------------------- training loss
    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        """The training loss (so that DistributedDataParallel sees a forward call)."""
        return self.loss(batch)

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        """The world-model loss of a batch of (B, T) windows from the episode store.

        batch: image (B, T, S, S, 3) uint8, proprio (B, T, P), action (B, T, A) = a_{t-1},
        is_first (B, T) bool. Returns (scalar loss, metrics).
        """
        c = self.config
        obs = {"image": batch["image"], "proprio": batch["proprio"]}
        post, prior = self._posterior_sequence(obs, batch["action"], batch["is_first"], None,
                                               c.sample_latent)
        feats = self.features(post)
        b, t = feats.shape[:2]
        flat = feats.reshape(b * t, -1)
        target = self._image_to_net(batch["image"].reshape(b * t, *batch["image"].shape[2:]))
        pred = self._nets["decoder"](flat, c.channels_last)
        image_loss = (pred - target).square().sum((1, 2, 3)).mean()
        proprio_target = batch["proprio"].to(self.device, torch.float32).reshape(b * t, -1)
        proprio_loss = (self.proprio_decoder(flat) - proprio_target).square().sum(-1).mean()
        kl_dyn = gaussian_kl(post["mean"].detach(), post["std"].detach(), prior["mean"],
                             prior["std"])
        kl_rep = gaussian_kl(post["mean"], post["std"], prior["mean"].detach(),
                             prior["std"].detach())
        dyn = kl_dyn.clamp(min=c.free_nats).mean()
        rep = kl_rep.clamp(min=c.free_nats).mean()
        total = (c.image_scale * image_loss + c.proprio_scale * proprio_loss + c.kl_dyn * dyn
                 + c.kl_rep * rep)
        aux = {}
        if self.aux_decoder is not None:
            aux_target = self.aux_targets(batch[c.aux_key]).reshape(b * t, -1)
            aux_loss = (self.aux_decoder(flat) - aux_target).square().sum(-1).mean()
            total = total + c.aux_scale * aux_loss
            aux = {"aux_loss": aux_loss.detach()}
        metrics = {**aux, "loss": total.detach(), "image_loss": image_loss.detach(),
                   "proprio_loss": proprio_loss.detach(), "kl": kl_dyn.detach().mean(),
                   "image_mse": (pred.detach() - target).square().mean()}
        return total, metrics
