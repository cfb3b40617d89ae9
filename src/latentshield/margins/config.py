"""Typed, validated training configurations of the three margin kinds, with presets.

* `ClassifierConfig` — the classifier margin ("NoGP", latent-cbf-paper eq. 6, δ = 0.75);
* `SmoothConfig` — the smooth gradient-penalty margin ("GP", latent-cbf-paper eq. 8–9);
* `ProjectorConfig` — the failure projector of anysafe-paper eq. 3–4.

Presets are functions: ``tiny()`` (tests, seconds), ``quick()`` (CPU demo, a minute or two),
``paper()`` (the papers' sizes: [512, 512] SiLU MLP margins, a 2-layer projector to 32 dims).
Unknown keys and bad values are errors naming the field.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar

PRESETS = ("tiny", "quick", "paper")


def _positive_int(owner: str, name: str, value: Any, *, allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{owner}.{name} must be a positive integer, got {value!r}")


def _number(owner: str, name: str, value: Any, *, positive: bool = False,
            low: float | None = None, high: float | None = None) -> None:
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if ok and positive:
        ok = value > 0
    if ok and low is not None:
        ok = value >= low
    if ok and high is not None:
        ok = value <= high
    if not ok:
        bounds = "a positive number" if positive else "a finite number"
        if low is not None or high is not None:
            bounds = f"a number in [{low if low is not None else '-inf'}, " \
                     f"{high if high is not None else 'inf'}]"
        raise ValueError(f"{owner}.{name} must be {bounds}, got {value!r}")


def _hidden(owner: str, value: Any) -> tuple[int, ...]:
    try:
        sizes = tuple(value)
    except TypeError:
        raise ValueError(f"{owner}.hidden must be a sequence of positive integers, got "
                         f"{value!r}") from None
    if not sizes or any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in sizes):
        raise ValueError(f"{owner}.hidden must be a non-empty sequence of positive integers, "
                         f"got {value!r}")
    return sizes


def _common(cfg: Any) -> None:
    owner = type(cfg).__name__
    if cfg.preset not in (*PRESETS, "custom"):
        raise ValueError(f"{owner}.preset must be one of {[*PRESETS, 'custom']}, got "
                         f"{cfg.preset!r}")
    for name in ("batch_size", "steps", "log_every"):
        _positive_int(owner, name, getattr(cfg, name))
    _positive_int(owner, "max_episodes", cfg.max_episodes, allow_none=True)
    _number(owner, "lr", cfg.lr, positive=True)
    if isinstance(cfg.seed, bool) or not isinstance(cfg.seed, int) or cfg.seed < 0:
        raise ValueError(f"{owner}.seed must be a non-negative integer, got {cfg.seed!r}")


class _ConfigMixin:
    """JSON round trip and checked `replace` shared by the margin configs."""

    kind: ClassVar[str]

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)  # type: ignore[call-overload]
        return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]):
        names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown {cls.__name__} key(s) {unknown}; valid keys are "
                             f"{sorted(names)}")
        return cls(**data)

    def replace(self, **overrides: Any):
        names = {f.name for f in dataclasses.fields(self)}  # type: ignore[arg-type]
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise TypeError(f"unknown {type(self).__name__} field(s) {unknown}; valid fields "
                            f"are {sorted(names)}")
        return dataclasses.replace(self, **overrides)  # type: ignore[type-var]

    @classmethod
    def preset_named(cls, name: str, **overrides: Any):
        if name not in PRESETS:
            raise ValueError(f"unknown margin preset {name!r}; valid: {list(PRESETS)}")
        return getattr(cls, name)(**overrides)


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

    preset: str = "custom"
    hidden: tuple[int, ...] = (512, 512)
    delta: float = 0.75
    lr: float = 3e-4
    batch_size: int = 256
    steps: int = 5000
    max_episodes: int | None = None
    log_every: int = 100
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", _hidden("ClassifierConfig", self.hidden))
        _common(self)
        _number("ClassifierConfig", "delta", self.delta, low=0.0, high=1.0)
        if self.batch_size < 2:
            raise ValueError("ClassifierConfig.batch_size must be at least 2 (one per class)")



@dataclass(frozen=True)
class SmoothConfig(_MLPMarginPresets):
    """The smooth margin: WGAN-GP + sign loss (latent-cbf-paper eq. 8–9, §9.2 defaults).

    L = λ_w (E ℓ(z⁻) − E ℓ(z⁺)) + λ_gp E (‖∇ℓ(ẑ)‖ − β)² + λ_sign L_sign^{δ = sign_delta}, with ẑ
    uniform interpolates between a safe and a failed feature. Same network and class-balanced
    batches as `ClassifierConfig`.
    """

    kind: ClassVar[str] = "gp"

    preset: str = "custom"
    hidden: tuple[int, ...] = (512, 512)
    lambda_w: float = 0.1
    lambda_sign: float = 1.0
    lambda_gp: float = 10.0
    beta: float = 0.1
    sign_delta: float = 0.0
    lr: float = 3e-4
    batch_size: int = 256
    steps: int = 5000
    max_episodes: int | None = None
    log_every: int = 100
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", _hidden("SmoothConfig", self.hidden))
        _common(self)
        for name in ("lambda_w", "lambda_sign", "lambda_gp", "beta"):
            _number("SmoothConfig", name, getattr(self, name), low=0.0)
        _number("SmoothConfig", "sign_delta", self.sign_delta, low=0.0, high=1.0)
        if self.batch_size < 2:
            raise ValueError("SmoothConfig.batch_size must be at least 2 (one per class)")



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

    preset: str = "custom"
    hidden: int | None = None
    out_dim: int = 32
    lr: float = 3e-4
    batch_size: int = 256
    steps: int = 5000
    hard_fraction: float = 0.5
    hard_candidates: int = 32
    max_episodes: int | None = None
    log_every: int = 100
    seed: int = 0

    def __post_init__(self) -> None:
        _common(self)
        _positive_int("ProjectorConfig", "hidden", self.hidden, allow_none=True)
        _positive_int("ProjectorConfig", "out_dim", self.out_dim)
        _positive_int("ProjectorConfig", "hard_candidates", self.hard_candidates)
        _number("ProjectorConfig", "hard_fraction", self.hard_fraction, low=0.0, high=1.0)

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
