"""Latent reachability: Bellman targets, replay, imagination, DDPG, the training loop and its
evaluation against ground truth."""

from latentshield.reach.buffer import ReplayBuffer
from latentshield.reach.config import ValueConfig
from latentshield.reach.ddpg import DDPG, Actor, Critic, DDPGConfig, polyak
from latentshield.reach.imagination import ImaginationEnv, ImaginedStep
from latentshield.reach.nominal import ChunkNominal, DiffusionNominal, load_nominal
from latentshield.reach.run import ValueRun, load_value_run
from latentshield.reach.targets import GammaSchedule, avoid_target
from latentshield.reach.train import train_value

__all__ = ["DDPG", "Actor", "ChunkNominal", "Critic", "DDPGConfig", "DiffusionNominal",
           "GammaSchedule", "ImaginationEnv", "ImaginedStep", "ReplayBuffer", "ValueConfig",
           "ValueRun", "avoid_target", "load_nominal", "load_value_run", "polyak",
           "train_value"]
