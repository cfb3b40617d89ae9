"""Latent reachability: Bellman targets, replay, and (to come) DDPG in imagination."""

from latentshield.reach.buffer import ReplayBuffer
from latentshield.reach.targets import GammaSchedule, avoid_target

__all__ = ["GammaSchedule", "ReplayBuffer", "avoid_target"]
