"""Latent reachability: Bellman targets, replay, and (to come) DDPG in imagination."""

from latentshield.reach.buffer import ReplayBuffer
from latentshield.reach.ddpg import DDPG, Actor, Critic, DDPGConfig, polyak
from latentshield.reach.imagination import ImaginationEnv, ImaginedStep
from latentshield.reach.targets import GammaSchedule, avoid_target

__all__ = ["DDPG", "Actor", "Critic", "DDPGConfig", "GammaSchedule", "ImaginationEnv",
           "ImaginedStep", "ReplayBuffer", "avoid_target", "polyak"]
