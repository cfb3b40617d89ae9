"""Run-time safety filters: the `SafetyFilter` interface, filters, samplers and a gym wrapper;
`FilterRow` and `FilterEvaluation` type the rows and results of the closed-loop evaluation
(`latentshield.filters.evaluate`).

``action, info = filt(obs, nominal)`` with `nominal` (A,) or a chunk (H, A); see
`latentshield.filters.base` for the contract and the critic / actor / sampler protocols, and
`latentshield.filters.observation` for what an observation must be (uint8 images, finite
proprio; `FilterInputError` otherwise).
"""

from latentshield.filters.admissibility import cbf_feasible, nearest_feasible
from latentshield.filters.base import (
    ActionSampler,
    ActionScorer,
    Actor,
    Critic,
    FilterInfo,
    SafetyFilter,
    validate_nominal,
)
from latentshield.filters.constraint_conditioned import (
    ConstraintConditionedFilter,
    value_threshold,
)
from latentshield.filters.latent import LatentFilter
from latentshield.filters.least_restrictive import LeastRestrictiveFilter
from latentshield.filters.observation import (
    FilterInputError,
    FilterInputTypeError,
    check_observation,
)
from latentshield.filters.passthrough import NoFilter
from latentshield.filters.registry import make, names
from latentshield.filters.results import FilterEvaluation, FilterRow
from latentshield.filters.sampled_cbf import ModelBasedCBFFilter, SampledCBFFilter
from latentshield.filters.samplers import (
    GridSampler,
    InterpolationRow,
    InterpolationSampler,
    LocalSampler,
)
from latentshield.filters.scoring import ImaginedValueScorer, QScorer
from latentshield.filters.wrapper import SafetyFilterWrapper

__all__ = ["ActionSampler", "ActionScorer", "Actor", "ConstraintConditionedFilter", "Critic",
           "FilterEvaluation", "FilterInfo", "FilterInputError", "FilterInputTypeError",
           "FilterRow", "GridSampler", "ImaginedValueScorer", "InterpolationRow",
           "InterpolationSampler", "LatentFilter", "LeastRestrictiveFilter", "LocalSampler",
           "ModelBasedCBFFilter", "NoFilter", "QScorer", "SafetyFilter", "SafetyFilterWrapper",
           "SampledCBFFilter", "cbf_feasible", "check_observation", "make", "names",
           "nearest_feasible", "validate_nominal", "value_threshold"]
