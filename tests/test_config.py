"""The one config base (`latentshield.config`, issue 15 point 4): its validators worked by hand,
every stage config refusing a bad value when built, and the configs' dicts — the stage cache
keys and the run folders' config.json — unchanged by the redesign (digests of the dicts the code
before it wrote)."""

from __future__ import annotations

import ast
import dataclasses
import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest

from latentshield import benchmarks
from latentshield import config as c
from latentshield.benchmarks.dubins.spec import SpecTypeError
from latentshield.config import ConfigTypeError
from latentshield.demo.config import DemoConfig
from latentshield.margins.config import ClassifierConfig, ProjectorConfig, SmoothConfig, config_for
from latentshield.policies.diffusion.config import DiffusionPolicyConfig
from latentshield.reach.config import ValueConfig
from latentshield.reach.ddpg import DDPGConfig
from latentshield.worldmodels.rssm.config import RSSMConfig

STAGES = (ValueConfig, DiffusionPolicyConfig, ClassifierConfig, SmoothConfig, ProjectorConfig,
          RSSMConfig)
PRESETS = ("tiny", "quick", "paper")


def _refused(check, value, kind=ValueError, match=None):
    with pytest.raises(kind, match=match) as err:
        check("X.f", value)
    return err.value


# ---------------------------------------------------------------- validators
def test_integer():
    assert c.POSITIVE_INT("X.f", 3) == 3
    got = c.POSITIVE_INT("X.f", np.int64(3))
    assert got == 3 and type(got) is int
    err = _refused(c.POSITIVE_INT, 0, match=r"^X\.f must be a positive integer, got 0$")
    assert not isinstance(err, TypeError)
    for wrong in (True, 10.0, "3", None):
        err = _refused(c.POSITIVE_INT, wrong, ConfigTypeError, match="X.f must be a positive")
        assert isinstance(err, TypeError) and isinstance(err, ValueError)
    assert c.NON_NEGATIVE_INT("X.f", 0) == 0
    _refused(c.NON_NEGATIVE_INT, -1, match="a non-negative integer, got -1")
    between = c.integer(8, 1024)
    assert between("X.f", 8) == 8 and between("X.f", 1024) == 1024
    _refused(between, 1025, match=r"an integer in \[8, 1024\], got 1025")
    _refused(c.integer(2), 1, match="an integer ≥ 2")


def test_real():
    assert c.real()("X.f", -3) == -3 and type(c.real()("X.f", -3)) is int  # kept as given
    got = c.real()("X.f", np.float32(0.5))
    assert got == 0.5 and type(got) is float
    assert type(c.real(as_float=True)("X.f", 1)) is float
    for bad in (math.nan, math.inf, -math.inf):
        _refused(c.real(), bad, match="a finite number")
    for wrong in (True, "0.1", None, [1.0]):
        _refused(c.real(), wrong, ConfigTypeError)
    _refused(c.POSITIVE_REAL, 0, match="must be a positive finite number, got 0")
    assert c.NON_NEGATIVE_REAL("X.f", 0.0) == 0.0
    half_open = c.real(0.0, 1.0, low_open=True)
    assert half_open("X.f", 1) == 1
    _refused(half_open, 0.0, match=r"a number in \(0, 1\], got 0.0")
    _refused(c.real(1.0), 0.5, match="a finite number ≥ 1")
    _refused(c.real(high=2.0, high_open=True), 2, match="a finite number < 2")


def test_probability_flag_text_and_choices():
    p = c.probability()
    assert p("X.f", 0) == 0 and p("X.f", 1.0) == 1.0
    _refused(p, 1.0000001, match=r"\[0, 1\]")
    _refused(c.probability(high_open=True), 1, match=r"\[0, 1\)")
    assert c.FLAG("X.f", True) is True
    assert c.FLAG("X.f", np.bool_(False)) is False
    _refused(c.FLAG, "False", ConfigTypeError, match=r"X\.f must be a bool.*'False' \(str\)")
    _refused(c.FLAG, 0, ConfigTypeError)
    assert c.text()("X.f", "") == ""
    _refused(c.text(nonempty=True), "", match="a non-empty string")
    _refused(c.text(), 3, ConfigTypeError, match=r"a string, got 3 \(int\)")
    names = c.one_of("paper", "actor")
    assert names("X.f", "actor") == "actor"
    _refused(names, "Actor", match=r"one of \['paper', 'actor'\], got 'Actor'")


def test_optional_and_tuple_of():
    maybe = c.optional(c.POSITIVE_INT)
    assert maybe("X.f", None) is None and maybe("X.f", 2) == 2
    _refused(maybe, 0, match="a positive integer or None, got 0")
    sizes = c.tuple_of(c.POSITIVE_INT, min_len=1, distinct=True)
    assert sizes("X.f", [32, np.int64(64)]) == (32, 64)
    _refused(sizes, (), match="a non-empty tuple of distinct values, each a positive integer")
    _refused(sizes, (8, 8), match="distinct")
    _refused(sizes, (8, 0), match="each a positive integer")
    _refused(sizes, (8, "16"), ConfigTypeError)  # an item of the wrong type
    _refused(sizes, "12", ConfigTypeError)  # text is not a sequence of numbers
    _refused(sizes, 12, ConfigTypeError)
    pair = c.tuple_of(c.real(as_float=True), length=2)
    assert pair("X.f", [0, 1]) == (0.0, 1.0)
    _refused(pair, (1.0,), match="a tuple of 2")


def test_a_check_around_another_modules_validator_names_the_field():
    def alpha(value):
        if not 0 <= value <= 1:
            raise ValueError(f"alpha must be a number in [0, 1], got {value!r}")
        return float(value)

    check = c.Check("a rate", alpha)
    assert check("X.f", 1) == 1.0
    _refused(check, 2, match=r"^X\.f: alpha must be a number in \[0, 1\], got 2$")
    _refused(check, "a", ConfigTypeError, match=r"^X\.f: ")  # its TypeError


def test_doublings():
    assert c.doublings("X.image_size", 64, 4, "cnn_minres") == 4
    assert c.doublings("X.image_size", 8, 4, "cnn_minres") == 1
    for bad in (20, 4, 2):
        with pytest.raises(ValueError, match=rf"X\.image_size {bad} must be cnn_minres \(4\)"):
            c.doublings("X.image_size", bad, 4, "cnn_minres")


def test_spec_type_error_is_the_config_type_error():
    assert SpecTypeError is ConfigTypeError
    assert issubclass(SpecTypeError, TypeError) and issubclass(SpecTypeError, ValueError)


# ---------------------------------------------------------------- declarations
@pytest.mark.parametrize("cls", (*STAGES, DDPGConfig, DemoConfig))
def test_every_field_declares_its_check_once(cls):
    for f in dataclasses.fields(cls):
        assert isinstance(c.check_of(cls, f.name), c.Check), f.name

    @dataclasses.dataclass(frozen=True)
    class Undeclared(c.Config):
        steps: int = 3

    with pytest.raises(TypeError, match="Undeclared.steps declares no check"):
        Undeclared()


def test_the_learner_fields_of_a_value_config_are_ddpgs():
    for name in ("hidden", "critic_lr", "actor_lr", "tau", "batch_size", "replay_size",
                 "exploration_std", "bootstrap"):
        assert c.check_of(ValueConfig, name) is c.check_of(DDPGConfig, name)
    assert ValueConfig().exploration_std == 0.3 and DDPGConfig().exploration_std == 0.1
    with pytest.raises(ValueError, match=r"ValueConfig\.tau must be a number in \(0, 1\]"):
        ValueConfig(tau=0.0)


def test_config_py_imports_nothing_of_the_package():
    source = Path(c.__file__).read_text()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom):
            assert not (node.module or "").startswith("latentshield"), node.module
        elif isinstance(node, ast.Import):
            assert not any(a.name.startswith("latentshield") for a in node.names)


@pytest.mark.parametrize("cls, bad, match", [
    (RSSMConfig, {"steps": 0}, r"RSSMConfig\.steps must be a positive integer, got 0"),
    (RSSMConfig, {"amp": "False"}, r"RSSMConfig\.amp must be a bool"),
    (RSSMConfig, {"holdout_fraction": 1.0}, r"holdout_fraction must be a number in \(0, 1\)"),
    (RSSMConfig, {"image_size": 20}, "cnn_minres"),
    (RSSMConfig, {"cnn_kernel": 3}, "cnn_kernel"),
    (RSSMConfig, {"aux_key": "state"}, "aux_key and aux_dim go together"),
    (ValueConfig, {"mix": 1.5}, r"ValueConfig\.mix must be a number in \[0, 1\]"),
    (ValueConfig, {"bootstrap": "nominal"}, "bootstrap must be one of"),
    (ValueConfig, {"gamma": 1.0}, r"ValueConfig\.gamma must be a number in \[0, 1\)"),
    (ValueConfig, {"hidden": (32, 0)}, "hidden"),
    (DDPGConfig, {"critic_lr": math.nan}, "critic_lr"),
    (DiffusionPolicyConfig, {"clip_sample": 1}, "clip_sample must be a bool"),
    (DiffusionPolicyConfig, {"adam_betas": (0.9,)}, "adam_betas must be a tuple of 2"),
    (DiffusionPolicyConfig, {"ema_decay": 1.0}, r"ema_decay must be a number in \[0, 1\)"),
    (DiffusionPolicyConfig, {"kernel_size": 4}, "kernel_size must be odd"),
    (DiffusionPolicyConfig, {"denoiser": "transformer"}, "denoiser must be one of"),
    (ClassifierConfig, {"batch_size": 1}, r"batch_size must be an integer ≥ 2 \(one per"),
    (ClassifierConfig, {"preset": "huge"}, "preset must be one of"),
    (SmoothConfig, {"beta": -1.0}, r"SmoothConfig\.beta must be a non-negative"),
    (ProjectorConfig, {"hard_fraction": 2}, "hard_fraction"),
    (ProjectorConfig, {"max_episodes": 0}, "a positive integer or None"),
])
def test_a_bad_value_is_refused_when_the_config_is_built(cls, bad, match):
    with pytest.raises(ValueError, match=match):
        cls(**bad)
    with pytest.raises(ValueError, match=match):  # and by replace, which checks again
        cls().replace(**bad)


def test_demo_config_checks_its_stage_presets_and_overrides_when_built():
    for bad, match in (({"wm_preset": "huge"}, r"wm_preset must be one of \['tiny', 'quick'"),
                       ({"margin_preset": "custom"}, "margin_preset"),
                       ({"value_preset": "Quick"}, "value_preset"),
                       ({"policy_preset": None}, "policy_preset"),
                       ({"wm": {"steps": 0}}, r"DemoConfig\.wm: steps must be a positive "
                                              "integer, got 0"),
                       ({"wm": {"holdout_fraction": 1.0}},
                        r"holdout_fraction must be a number in \(0, 1\)"),
                       ({"wm": {"stepz": 3}}, r"DemoConfig\.wm: unknown field\(s\) \['stepz'\]"),
                       ({"wm": [("steps", 3)]}, "DemoConfig.wm must be a mapping of RSSMConfig"),
                       ({"wm": {"seed": 3}}, r"DemoConfig\.wm cannot set \['seed'\]"),
                       ({"policy": {"image_size": 32}}, "cannot set"),
                       ({"margin": {"gp_weight": 1.0}}, "unknown field"),  # not every kind's
                       ({"wm_amp": "yes"}, "wm_amp must be a bool"),
                       ({"margin": {"steps": 2.5}}, "DemoConfig.margin: steps"),
                       ({"value": {"updates": -1}}, "DemoConfig.value: updates"),
                       ({"value_cond": {"updates": 0}}, "DemoConfig.value_cond: updates"),
                       ({"policy": {"steps": True}}, "DemoConfig.policy: steps"),
                       ({"filter_alphas": (0.7, 0.7)}, "filter_alphas.*distinct"),
                       ({"filter_alphas": (1.5,)}, r"filter_alphas: alpha must be a number in "),
                       ({"filter_reference_eps": (math.inf,)}, "filter_reference_eps: eps"),
                       ({"gamma": 0.0}, "gamma"), ({"seed": -1}, "seed"),
                       ({"hj_check": "False"}, "hj_check"), ({"device": ""}, "device")):
        with pytest.raises(ValueError, match=match):
            DemoConfig.preset_named("tiny", **bad)
    cfg = DemoConfig.tiny(filter_alphas=[0, 1], wm={"amp": False, "steps": np.int64(5)})
    assert cfg.filter_alphas == (0.0, 1.0) and type(cfg.wm["steps"]) is int
    assert list(cfg.wm) == ["steps", "amp"]  # RSSMConfig's field order, whatever was given
    with pytest.raises(TypeError):  # read-only
        cfg.wm["steps"] = 6
    assert cfg.to_dict()["wm"] == {"steps": 5, "amp": False}
    assert DemoConfig.from_dict(cfg.to_dict()) == cfg


# ---------------------------------------------------------------- dicts, round trips, presets
def _demo_stage_configs(name, monkeypatch):
    """The stage configs of demo preset `name` as its stages build them (demo/stages/training.py)
    for a store of proprio size 2 and action size 1 at the demo's image size; tiny and quick
    with the state auxiliary they had at the golden dump (off in every preset since
    2026-12-22, issue 14), quick with the policy's encoder width of then (16)."""
    from latentshield import precision
    from latentshield.demo.stages import training

    cfg = DemoConfig.preset_named(name)
    if name != "paper":
        cfg = cfg.replace(wm_aux_state=True)
    if name == "quick":  # the policy's encoder width at the dump (8 since 2026-12-24)
        assert cfg.policy == {"cnn_depth": 8}
        cfg = cfg.replace(policy={})
    monkeypatch.setattr(precision, "_cpu_native", lambda: True)  # the golden dump's AMX CPU
    monkeypatch.setattr(training, "_store_sizes", lambda store: {
        "proprio_dim": 2, "action_dim": 1, "image_size": cfg.image_size})
    monkeypatch.setattr(training, "_store_benchmark", lambda store: benchmarks.get("dubins-gap"))
    return {"wm": training.wm_config(cfg, Path("store")),
            "value-s1": training.value_config(cfg, seed=1),
            "policy": training.policy_config(cfg, Path("store"))}


def _dicts(monkeypatch):
    out = {}
    for cls in STAGES:
        out[f"{cls.__name__}.default"] = cls().to_dict()
        for name in PRESETS:
            back = _CHANGED_SINCE.get(f"{cls.__name__}.{name}", {})
            out[f"{cls.__name__}.{name}"] = getattr(cls, name)(**back).to_dict()
    out["DDPGConfig.default"] = dataclasses.asdict(DDPGConfig())
    for name in PRESETS:
        out[f"DDPGConfig.value.{name}"] = dataclasses.asdict(ValueConfig.preset_named(name).ddpg())
        out[f"DemoConfig.{name}"] = _before(DemoConfig.preset_named(name).to_dict())
        for stage, cfg in _demo_stage_configs(name, monkeypatch).items():
            out[f"demo.{name}.{stage}"] = cfg.to_dict()
    out["DemoConfig.paper.cpu"] = _before(DemoConfig.paper(device="cpu").to_dict())
    out["DemoConfig.paper.reproduce"] = _before(DemoConfig.preset_named(
        "paper", device="cpu", seed=3, workers=2).to_dict())
    return out


#: preset values changed after the golden dump, mapped back to the dump's (the quick GP
#: margin's flatter gradient target, 2026-12-22: `SmoothConfig.quick`)
_CHANGED_SINCE = {"SmoothConfig.quick": {"beta": 0.1, "lambda_gp": 10.0}}

#: DemoConfig fields added after the golden dump (each changes only its own stage's key, and
#: only where set: wm_probe_windows, rollout_batch and filter_sampler, 2026-12-22)
_ADDED_LATER = ("closed_loop_margin", "closed_loop_fallback", "closed_loop_horizon", "pusht",
                "closed_loop_zones", "zone_near", "wm_probe_windows", "rollout_batch",
                "filter_sampler")


def _before(d: dict) -> dict:
    """`d` as the golden dump's fields had it: without the fields added after it (they must be
    present); the stage overrides (``wm``, ``margin``, ``value``, ``value_cond``, ``policy``,
    2026-12-22) as the fields they replaced (``wm_steps``, ``wm_holdout``, ``margin_steps``,
    ``value_updates``, ``policy_steps``; ``cond_value_updates`` came after the dump); the quick
    preset's ``wm_amp`` as it was then (True; None, "where native", since 2026-12-22)."""
    for name in _ADDED_LATER:
        d.pop(name)
    assert set(d["wm"]) <= {"steps", "holdout_fraction"} and set(d["margin"]) <= {"steps"}
    if d["preset"] == "quick":  # the policy's narrower encoder (2026-12-24), after the dump
        assert d["policy"] == {"cnn_depth": 8}
        d["policy"] = {}
    assert set(d["value"]) <= {"updates"} and set(d["policy"]) <= {"steps"}
    assert set(d["value_cond"]) <= {"updates"}
    old: dict = {}
    for key, value in d.items():
        if key == "wm":
            old |= {"wm_steps": value.get("steps"), "wm_holdout": value.get("holdout_fraction")}
        elif key in ("margin", "policy"):
            old[f"{key}_steps"] = value.get("steps")
        elif key == "value":
            old["value_updates"] = value.get("updates")
        elif key != "value_cond":
            old[key] = value
    if old["preset"] == "quick":
        assert old["wm_amp"] is None
        old["wm_amp"] = True
        # the anysafe chain's held random actions (2026-12-24), a field added after the dump
        assert old.pop("anysafe_collect") == "random_held"
        # the filters stages' episodes 50 at a time (2026-12-24), also added after the dump
        assert old.pop("filter_batch") == 50
    if old["preset"] in ("tiny", "quick"):
        assert old["wm_aux_state"] is False
        old["wm_aux_state"] = True
    return old


def test_no_preset_trains_a_world_model_with_the_simulator_state(monkeypatch):
    from latentshield.demo.stages import training

    monkeypatch.setattr(training, "_store_sizes", lambda store: {
        "proprio_dim": 2, "action_dim": 1, "image_size": 16})
    monkeypatch.setattr(training, "_store_benchmark", lambda store: benchmarks.get("dubins-gap"))
    for name in PRESETS:
        cfg = DemoConfig.preset_named(name)
        assert cfg.wm_aux_state is False
        wm = training.wm_config(cfg, Path("store"))
        assert wm.aux_key == "" and wm.aux_dim == 0
        assert RSSMConfig.preset_named(name).aux_key == ""
    wm = training.wm_config(DemoConfig.tiny(wm_aux_state=True), Path("store"))
    assert wm.aux_key == "state" and wm.aux_dim == 3  # the research option, when asked for


# sha256 (first 16 hex digits) of repr(dict) — keys in order, values with their types — as the
# code before the config base wrote them (the golden dump of issue 15 point 4)
GOLDEN = {
    "ValueConfig.default": "28635373eb1fba52", "ValueConfig.tiny": "090a9dd8ee58744f",
    "ValueConfig.quick": "751f0430698814df", "ValueConfig.paper": "5aeb91b93e1c6e03",
    "DiffusionPolicyConfig.default": "9f47f7328b4a1438",
    "DiffusionPolicyConfig.tiny": "47ec179cca08d313",
    "DiffusionPolicyConfig.quick": "f20bd21b0f86d539",
    "DiffusionPolicyConfig.paper": "bc59739437ae8567",
    "ClassifierConfig.default": "f22ba760eda558e9", "ClassifierConfig.tiny": "e18b1bcc8394b3d8",
    "ClassifierConfig.quick": "2ebe685763330dc2", "ClassifierConfig.paper": "6f1573ce1c65fcd7",
    "SmoothConfig.default": "06092d75e9158f0b", "SmoothConfig.tiny": "0e7ee2f5b2ad68d3",
    "SmoothConfig.quick": "35ccc6f49e33191c", "SmoothConfig.paper": "1481798dc06b2e2d",
    "ProjectorConfig.default": "04462f5d8b501ba4", "ProjectorConfig.tiny": "d930d1b1ccdc0e1f",
    "ProjectorConfig.quick": "b17f960a4ba70a3f", "ProjectorConfig.paper": "22dc71ba23e4d34c",
    "RSSMConfig.default": "79bc9724a559a404", "RSSMConfig.tiny": "2ae027ef496f119c",
    "RSSMConfig.quick": "4289c99ab7306665", "RSSMConfig.paper": "88a8d155b1252f5b",
    "DDPGConfig.default": "62d9f56cc2441808", "DDPGConfig.value.tiny": "8a35a04ebdfca066",
    "DDPGConfig.value.quick": "a58023e4073051ab", "DDPGConfig.value.paper": "8a84a9bbcffb1d16",
    "DemoConfig.tiny": "8f8cb6c490ce7953", "DemoConfig.quick": "574290e6f7f56ca5",
    "DemoConfig.paper": "5e17633362cd877d", "DemoConfig.paper.cpu": "5569443a70a55b59",
    "DemoConfig.paper.reproduce": "39edc12cb3acdcf3",
    "demo.tiny.wm": "036fb950ca0b37d4", "demo.tiny.value-s1": "9a37989b1252b916",
    "demo.tiny.policy": "47ec179cca08d313", "demo.quick.wm": "f8f060adcb00cbc8",
    "demo.quick.value-s1": "1a4a6840911635b8", "demo.quick.policy": "f20bd21b0f86d539",
    "demo.paper.wm": "88a8d155b1252f5b", "demo.paper.value-s1": "87d69b4a34abc790",
    "demo.paper.policy": "bc59739437ae8567",
}


def test_the_dicts_are_the_ones_the_code_before_wrote(monkeypatch):
    got = {k: hashlib.sha256(repr(d).encode()).hexdigest()[:16]
           for k, d in _dicts(monkeypatch).items()}
    assert got == GOLDEN
    # two in full, to read
    assert ValueConfig.tiny().to_dict() == {
        "preset": "tiny", "updates": 40, "num_envs": 16, "horizon": 4, "context": 2,
        "updates_per_iter": 8, "warmup_transitions": 64, "mix": 0.5, "gamma": 0.9999,
        "gamma_warmup": 10, "gamma_start": 0.9, "gamma_anneal": 20, "hidden": [32, 32],
        "critic_lr": 0.0003, "actor_lr": 0.0001, "tau": 0.005, "batch_size": 32,
        "replay_size": 2048, "exploration_std": 0.3, "bootstrap": "actor",
        "checkpoint_every": 20, "log_every": 10, "seed": 0}
    assert repr(ProjectorConfig.tiny().to_dict()) == (
        "{'preset': 'tiny', 'hidden': 32, 'out_dim': 8, 'lr': 0.003, 'batch_size': 64, "
        "'steps': 60, 'hard_fraction': 0.5, 'hard_candidates': 32, 'max_episodes': None, "
        "'log_every': 20, 'seed': 0}")


@pytest.mark.parametrize("cls", (*STAGES, DemoConfig))
def test_fields_added_later_leave_the_records_as_they_were_at_their_default(cls):
    defaults = {f.name: f.default for f in dataclasses.fields(cls)}
    for name, value in cls.ADDED_LATER.items():
        assert defaults[name] == value  # from_dict fills the left-out field back in
    if cls is DiffusionPolicyConfig:
        assert cls.ADDED_LATER == {"demonstrations": "all"}
        assert "demonstrations" not in cls.quick().to_dict()
        chosen = cls.quick(demonstrations="successful")
        assert chosen.to_dict()["demonstrations"] == "successful"
        assert cls.from_dict(json.loads(json.dumps(chosen.to_dict()))) == chosen


@pytest.mark.parametrize("cls", (*STAGES, DemoConfig))
def test_round_trip_presets_and_strict_keys(cls):
    for name in PRESETS:
        cfg = getattr(cls, name)()
        record = json.loads(json.dumps(cfg.to_dict()))  # as a run folder's config.json holds it
        assert cls.from_dict(record) == cfg and cls.preset_named(name) == cfg
        assert not any(isinstance(v, tuple) for v in cfg.to_dict().values())
    with pytest.raises(ConfigTypeError, match=rf"unknown {cls.__name__} key\(s\) \['nope'\]"):
        cls.from_dict({**cfg.to_dict(), "nope": 1})
    with pytest.raises(ConfigTypeError, match=rf"unknown {cls.__name__} field\(s\) \['nope'\]"):
        cfg.replace(nope=1)
    with pytest.raises(ValueError, match=f"unknown {cls.LABEL} preset 'huge'"):
        cls.preset_named("huge")
    with pytest.raises(ConfigTypeError):  # an override the preset has no field for
        cls.tiny(nope=1)


def test_a_record_without_a_later_field_loads_with_its_default():
    record = RSSMConfig.tiny().to_dict()
    del record["fused_adam"], record["ae_pretrain_fg_weight"]
    cfg = RSSMConfig.from_dict(record)
    assert cfg.fused_adam is True and cfg.ae_pretrain_fg_weight == 1.0
    assert config_for("gp", "tiny", seed=3) == SmoothConfig.tiny(seed=3)
