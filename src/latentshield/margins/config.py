"""Typed, validated training configurations of the three margin kinds, with presets.

* `ClassifierConfig` — the classifier margin ("NoGP", latent-cbf-paper eq. 6, δ = 0.75);
* `SmoothConfig` — the smooth gradient-penalty margin ("GP", latent-cbf-paper eq. 8–9);
* `ProjectorConfig` — the failure projector of anysafe-paper eq. 3–4.

Presets are functions: ``tiny()`` (tests, seconds), ``quick()`` (CPU demo, a minute or two),
``paper()`` (the papers' sizes: [512, 512] SiLU MLP margins, a 2-layer projector to 32 dims).
Each field declares its constraint (`latentshield.config`); unknown keys and bad values are
errors naming the field.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from latentshield.config import (
    NON_NEGATIVE_INT,
    NON_NEGATIVE_REAL,
    POSITIVE_INT,
    POSITIVE_REAL,
    Config,
    checked,
    integer,
    like,
    one_of,
    optional,
    probability,
    tuple_of,
)

PRESETS = Config.PRESETS
_PRESET = one_of(*PRESETS, "custom")
_HIDDEN = tuple_of(POSITIVE_INT, min_len=1)
_PAIR_BATCH = integer(2, what="an integer ≥ 2 (one per class)")


class _ConfigMixin(Config):
    """What the margin configs share: their presets' label and a `kind`, their key in
    `CONFIGS`."""

    LABEL = "margin"
    kind: ClassVar[str]


class _MLPMarginPresets(_ConfigMixin):
    """The presets shared by the two MLP margins (classifier and smooth)."""

    @classmethod
    def tiny(cls, **overrides: Any):
        return cls(preset="tiny", hidden=(32, 32), lr=3e-3, batch_size=64, steps=60,
                   log_every=20).replace(**overrides)

    @classmethod
    def quick(cls, **overrides: Any):
        return cls(preset="quick", steps=4000, max_episodes=1500).replace(**overrides)

    @classmethod
    def paper(cls, **overrides: Any):
        return cls(preset="paper", steps=20_000).replace(**overrides)


@dataclass(frozen=True)
class ClassifierConfig(_MLPMarginPresets):
    """The classifier margin: hinge sign loss with margin `delta` (latent-cbf-paper eq. 6).

    The margin is tanh(MLP(z)) with SiLU hidden layers `hidden`; each batch holds
    ``batch_size // 2`` safe and as many failed features (class-balanced). `max_episodes` caps
    the training episodes encoded (None: all of the training split).
    """

    kind: ClassVar[str] = "classifier"

    preset: str = checked("custom", _PRESET)
    hidden: tuple[int, ...] = checked((512, 512), _HIDDEN)
    delta: float = checked(0.75, probability())
    lr: float = checked(3e-4, POSITIVE_REAL)
    batch_size: int = checked(256, _PAIR_BATCH)
    steps: int = checked(5000, POSITIVE_INT)
    max_episodes: int | None = checked(None, optional(POSITIVE_INT))
    log_every: int = checked(100, POSITIVE_INT)
    seed: int = checked(0, NON_NEGATIVE_INT)


@dataclass(frozen=True)
class SmoothConfig(_MLPMarginPresets):
    """The smooth margin: WGAN-GP + sign loss (latent-cbf-paper eq. 8–9, §9.2 defaults).

    L = λ_w (E ℓ(z⁻) − E ℓ(z⁺)) + λ_gp E (‖∇ℓ(ẑ)‖ − β)² + λ_sign L_sign^{δ = sign_delta}, with ẑ
    uniform interpolates between a safe and a failed feature. Same network, class-balanced
    batches and schedule as `ClassifierConfig`.
    """

    kind: ClassVar[str] = "gp"

    @classmethod
    def quick(cls, **overrides: Any) -> SmoothConfig:
        """The quick preset with a flatter gradient target than §9.2's (β 0.03, λ_gp 30), for
        smaller step-to-step jumps (docs/pipeline.md, "GP margin smoothness")."""
        return super().quick(**{"beta": 0.03, "lambda_gp": 30.0, **overrides})

    # the network and schedule fields are declared as `ClassifierConfig` declares them
    preset: str = like(ClassifierConfig, "preset")
    hidden: tuple[int, ...] = like(ClassifierConfig, "hidden")
    lambda_w: float = checked(0.1, NON_NEGATIVE_REAL)
    lambda_sign: float = checked(1.0, NON_NEGATIVE_REAL)
    lambda_gp: float = checked(10.0, NON_NEGATIVE_REAL)
    beta: float = checked(0.1, NON_NEGATIVE_REAL)
    sign_delta: float = checked(0.0, probability())
    lr: float = like(ClassifierConfig, "lr")
    batch_size: int = like(ClassifierConfig, "batch_size")
    steps: int = like(ClassifierConfig, "steps")
    max_episodes: int | None = like(ClassifierConfig, "max_episodes")
    log_every: int = like(ClassifierConfig, "log_every")
    seed: int = like(ClassifierConfig, "seed")


@dataclass(frozen=True)
class ProjectorConfig(_ConfigMixin):
    """The failure projector (anysafe-paper eq. 3, Table VII), trained with MSE on pairs.

    Projector: Linear(F, H) → LayerNorm → SiLU → Linear(H, `out_dim`) → LayerNorm, with
    H = `hidden` (None: H = F, as in Table VII). Each batch holds `batch_size` pairs of training
    features; a fraction `hard_fraction` of them pairs a feature with the nearest (in position)
    of `hard_candidates` random others, so that near pairs — where the failure set's boundary
    lives — are not rare (0 gives the paper's uniform pairs).
    """

    kind: ClassVar[str] = "projector"

    preset: str = checked("custom", _PRESET)
    hidden: int | None = checked(None, optional(POSITIVE_INT))
    out_dim: int = checked(32, POSITIVE_INT)
    lr: float = checked(3e-4, POSITIVE_REAL)
    batch_size: int = checked(256, POSITIVE_INT)
    steps: int = checked(5000, POSITIVE_INT)
    hard_fraction: float = checked(0.5, probability())
    hard_candidates: int = checked(32, POSITIVE_INT)
    max_episodes: int | None = checked(None, optional(POSITIVE_INT))
    log_every: int = checked(100, POSITIVE_INT)
    seed: int = checked(0, NON_NEGATIVE_INT)

    @classmethod
    def tiny(cls, **overrides: Any) -> ProjectorConfig:
        return cls(preset="tiny", hidden=32, out_dim=8, lr=3e-3, batch_size=64, steps=60,
                   log_every=20).replace(**overrides)

    @classmethod
    def quick(cls, **overrides: Any) -> ProjectorConfig:
        return cls(preset="quick", steps=6000, max_episodes=1500).replace(**overrides)

    @classmethod
    def paper(cls, **overrides: Any) -> ProjectorConfig:
        return cls(preset="paper", steps=10_000, hard_fraction=0.0).replace(**overrides)


#: kind name → config class
CONFIGS: dict[str, type] = {c.kind: c for c in (ClassifierConfig, SmoothConfig, ProjectorConfig)}


def config_for(kind: str, preset: str = "quick", **overrides: Any):
    """The config of margin `kind` ("classifier", "gp", "projector") from a preset."""
    try:
        cls = CONFIGS[kind]
    except KeyError:
        raise ValueError(f"unknown margin kind {kind!r}; valid kinds are {sorted(CONFIGS)}") \
            from None
    return cls.preset_named(preset, **overrides)
