"""The diffusion nominal policy (latent-cbf-paper §9.2, Table 5; Chi et al. 2024): a DDPM over
action chunks conditioned on the last two images and headings.

    config.py    `DiffusionPolicyConfig` with presets tiny / quick / paper
    schedule.py  diffusers' DDPMScheduler / DDIMScheduler built from the config; the sampling loop
    model.py     observation encoder, FiLM 1-D U-Net (or MLP) denoiser, loss and sampling
    data.py      (o_{t−1}, o_t) → (a_t … a_{t+15}) windows from an episode store
    train.py     `train_diffusion_policy` → a run folder with periodic checkpoints
    run.py       the run folder's format
    policy.py    `DiffusionPolicy` (the `Policy` protocol) and its loaders
    rollouts.py  evaluation and rollouts of intermediate checkpoints from OOD starts
"""

from latentshield.policies.diffusion.config import DiffusionPolicyConfig
from latentshield.policies.diffusion.model import DiffusionPolicyModel
from latentshield.policies.diffusion.policy import (
    DiffusionPolicy,
    load_diffusion_model,
    load_diffusion_policy,
)
from latentshield.policies.diffusion.rollouts import (
    evaluate_policy,
    ood_start,
    rollout_checkpoints,
    rollout_metrics,
)
from latentshield.policies.diffusion.train import DataMismatchError, train_diffusion_policy

__all__ = [
    "DataMismatchError",
    "DiffusionPolicy",
    "DiffusionPolicyConfig",
    "DiffusionPolicyModel",
    "evaluate_policy",
    "load_diffusion_model",
    "load_diffusion_policy",
    "ood_start",
    "rollout_checkpoints",
    "rollout_metrics",
    "train_diffusion_policy",
]
