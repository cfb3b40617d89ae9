"""The data stage: an episode store, a window sampler, the train / held-out split, policies and
parallel collection."""

from latentshield.data.collect import collect, episode_seeds
from latentshield.data.merge import merge_stores
from latentshield.data.policies import Policy, RandomPolicy, make_policy, policy_names
from latentshield.data.sampler import WindowSampler
from latentshield.data.split import DataSplit
from latentshield.data.store import EpisodeStore, StoreError

__all__ = [
    "DataSplit",
    "EpisodeStore",
    "Policy",
    "RandomPolicy",
    "StoreError",
    "WindowSampler",
    "collect",
    "episode_seeds",
    "make_policy",
    "merge_stores",
    "policy_names",
]
