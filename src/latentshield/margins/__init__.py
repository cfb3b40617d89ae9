"""The margins stage: margin functions ℓ over world-model features and their calibration.

    margin(features (B, F), constraint (B, C) | None) → (B,) in [-1, 1], negative inside failure

Kinds: ``classifier`` (latent-cbf-paper eq. 6), ``gp`` (smooth, eq. 8–9) and ``projector`` (the
similarity margin of anysafe-paper eq. 3–5, with a conformally calibrated threshold δ, eq. 6).
"""

from latentshield.margins.base import Margin
from latentshield.margins.calibration import (
    conformal_threshold,
    detection_rates,
    similarity_threshold,
)
from latentshield.margins.classifier import hinge_sign_loss
from latentshield.margins.config import ClassifierConfig, ProjectorConfig, SmoothConfig, config_for
from latentshield.margins.constraints import Constraint, ConstraintLibrary
from latentshield.margins.encode import (
    FeatureSet,
    encode_observations,
    encode_states,
    episode_features,
)
from latentshield.margins.network import MLPMargin
from latentshield.margins.projector import (
    FailureProjector,
    SimilarityMargin,
    nominal_delta,
    similarity_target,
)
from latentshield.margins.run import load_margin, read_margin_config
from latentshield.margins.smooth import gradient_penalty, wgan_gp_loss

__all__ = ["ClassifierConfig", "Constraint", "ConstraintLibrary", "FailureProjector", "FeatureSet",
           "MLPMargin", "Margin", "ProjectorConfig", "SimilarityMargin", "SmoothConfig",
           "config_for", "conformal_threshold", "detection_rates", "encode_observations",
           "encode_states", "episode_features", "gradient_penalty", "hinge_sign_loss",
           "load_margin", "nominal_delta", "read_margin_config", "similarity_target",
           "similarity_threshold", "wgan_gp_loss"]
