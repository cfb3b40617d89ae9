"""The filters' input contract (issue 18, points 1 and 7): images must be uint8 (or integers in
[0, 255]), proprio finite, constraints of the size the critic and actor take, and every refusal
names the input. Runs on an untrained tiny RSSM and untrained value networks, so the image goes
through the real encoder (`_image_to_net` divides by 255 and would accept anything)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch

from latentshield import benchmarks
from latentshield.filters import (
    ConstraintConditionedFilter,
    FilterInputError,
    LeastRestrictiveFilter,
    NoFilter,
    SafetyFilterWrapper,
)
from latentshield.filters.evaluate import standard_filters
from latentshield.reach.run import networks
from latentshield.worldmodels.rssm import RSSMConfig
from latentshield.worldmodels.rssm.model import RSSMWorldModel

ROWS = ("none", "lr", "cbf_a0.9", "cbf_mb_a0.9", "anysafe")
C = 4  # constraint size of the conditioned networks


@pytest.fixture(scope="module")
def run():
    """An untrained tiny RSSM (16² images, proprio 2, action 1) and value networks, as the
    parts of a value run `standard_filters` reads; plus conditioned networks (C = 4)."""
    torch.manual_seed(0)
    wm = RSSMWorldModel(RSSMConfig.tiny(proprio_dim=2, action_dim=1)).eval()
    nets = networks(wm.feature_dim, 1, 0, (16, 16)).eval()
    cond = networks(wm.feature_dim, 1, C, (16, 16)).eval()
    return SimpleNamespace(world_model=wm, critic=nets["critic"], actor=nets["actor"],
                           constraint=None, path="tiny", cond=cond)


def make_filter(run, row):
    if row == "anysafe":
        return ConstraintConditionedFilter(run.world_model, run.cond["critic"],
                                           run.cond["actor"], constraint=np.zeros(C),
                                           delta=0.0, chunk_size=8)
    rows = standard_filters(run, ["none", "lr", "cbf", "cbf_mb"], alphas=(0.9,), chunk_size=8)
    return rows[row]()


@pytest.fixture(scope="module")
def obs0():
    env = benchmarks.make("dubins-gap", image_size=16)
    obs, _ = env.reset(seed=0)
    assert obs["image"].dtype == np.uint8
    return obs


def with_image(obs, image):
    return {"image": image, "proprio": obs["proprio"]}


def with_proprio(obs, proprio):
    return {"image": obs["image"], "proprio": proprio}


NOMINAL = np.array([0.25], np.float32)


# ---------------------------------------------------------------------- images
def test_issue_reproduction_float_image_in_unit_range_is_refused(run, obs0):
    # issue 18: `standard_filters(vr, ["lr"])["lr"]()`, reset with a real observation, then a
    # float image in [0, 1] returned an action.
    filt = standard_filters(run, ["lr"])["lr"]()
    filt.reset(obs0)
    filt(obs0, NOMINAL)  # the first step, at the reset's observation
    state = filt.state
    bad = with_image(obs0, obs0["image"].astype("float32") / 255)
    with pytest.raises(TypeError, match=r"obs\['image'\] has dtype float32 with values in "
                                        r"\[0\.\d+, 0\.\d+\].*uint8.*multiply by 255"):
        filt(bad, NOMINAL)
    # the refused call decided nothing: the posterior did not move and a valid step still works
    assert all(torch.equal(state[k], filt.state[k]) for k in state)
    action, info = filt(obs0, NOMINAL)
    assert action.shape == (1,) and np.isfinite(action).all()


BAD_IMAGES = {
    "float32 in [0, 1]": lambda im: im.astype(np.float32) / 255,
    "float64 in [0, 255]": lambda im: im.astype(np.float64),
    "float16": lambda im: im.astype(np.float16),
    "int64 holding 1000": lambda im: np.where(im > 100, 1000, im.astype(np.int64)),
    "int64 holding -5": lambda im: np.where(im > 100, -5, im.astype(np.int64)),
    "bool": lambda im: im > 127,
    "NaN float": lambda im: np.full(im.shape, np.nan, np.float32),
    "float tensor": lambda im: torch.from_numpy(im).float() / 255,
    "text": lambda im: np.full(im.shape, "a"),
    "batch of one": lambda im: im[None],
    "two channels": lambda im: im[..., :2],
    "empty": lambda im: np.zeros((0, 0, 3), np.uint8),
}


@pytest.mark.parametrize("row", ROWS)
@pytest.mark.parametrize("kind", list(BAD_IMAGES))
def test_bad_images_are_refused_at_reset_and_at_every_call_naming_the_image(run, obs0, row,
                                                                            kind):
    filt = make_filter(run, row)
    bad = with_image(obs0, BAD_IMAGES[kind](obs0["image"]))
    with pytest.raises((TypeError, ValueError), match=r"obs\['image'\]"):
        filt.reset(bad)
    filt.reset(obs0)
    with pytest.raises((TypeError, ValueError), match=r"obs\['image'\]"):
        filt(bad, NOMINAL)
    filt(obs0, NOMINAL)  # still at its first step: the refused call did not advance it


def test_the_messages_give_dtype_and_range(run, obs0):
    filt = make_filter(run, "lr")
    image = obs0["image"].astype(np.int64)
    image[0, 0, 0], image[1, 1, 1] = -5, 1000
    with pytest.raises(ValueError, match=r"int64 with values in \[-5, 1000\], outside "
                                         r"\[0, 255\]"):
        filt.reset(with_image(obs0, image))
    with pytest.raises(TypeError, match=r"float32 with no finite values and 768 NaN/inf"):
        filt.reset(with_image(obs0, np.full((16, 16, 3), np.nan, np.float32)))
    with pytest.raises(TypeError, match=r"dtype bool"):
        filt.reset(with_image(obs0, obs0["image"] > 0))


@pytest.mark.parametrize("row", ROWS)
def test_integer_images_in_range_are_the_uint8_image(run, obs0, row):
    def actions(image_of):
        torch.manual_seed(1)
        filt = make_filter(run, row)
        filt.reset(with_image(obs0, image_of(obs0["image"])))
        out = []
        for nominal in (0.25, -1.0, 0.9):
            a, info = filt(with_image(obs0, image_of(obs0["image"])), np.array([nominal]))
            out.append((a.tolist(), info.value, info.safe_value))
        return out

    expected = actions(lambda im: im)
    assert actions(lambda im: im.astype(np.int64)) == expected
    assert actions(lambda im: im.astype(np.uint16)) == expected
    assert actions(lambda im: torch.from_numpy(im.copy())) == expected


# ---------------------------------------------------------------------- proprio
BAD_PROPRIO = {
    "NaN": [math.nan, 0.0],
    "inf": [1.0, math.inf],
    "-inf": [-math.inf, 0.0],
    "beyond float32": np.array([1e39, 0.0]),
    "empty": np.zeros(0, np.float32),
    "three values": np.zeros(3, np.float32),
    "matrix": np.zeros((1, 2), np.float32),
    "bool": np.array([True, False]),
    "text": np.array(["1", "0"]),
    "None": None,
}


@pytest.mark.parametrize("row", ROWS)
@pytest.mark.parametrize("kind", list(BAD_PROPRIO))
def test_bad_proprio_is_refused_at_reset_and_at_a_step_naming_the_proprio(run, obs0, row, kind):
    if row == "none" and kind in ("three values", "empty"):
        pytest.skip("NoFilter without sizes takes a proprio vector of any size")
    filt = make_filter(run, row)
    bad = with_proprio(obs0, BAD_PROPRIO[kind])
    with pytest.raises((TypeError, ValueError), match=r"obs\['proprio'\]"):
        filt.reset(bad)
    filt.reset(obs0)
    filt(obs0, NOMINAL)
    with pytest.raises((TypeError, ValueError), match=r"obs\['proprio'\]"):  # a later step
        filt(bad, NOMINAL)
    action, _ = filt(obs0, NOMINAL)
    assert np.isfinite(action).all()


def test_nan_at_reset_names_the_input_not_the_actor(run, obs0):
    filt = make_filter(run, "cbf_a0.9")
    with pytest.raises(ValueError, match=r"obs\['proprio'\] must be finite") as err:
        filt.reset(with_proprio(obs0, np.array([math.nan, 0.0], np.float32)))
    assert "actor" not in str(err.value)


def test_observation_must_be_a_mapping_with_image_and_proprio(run, obs0):
    filt = make_filter(run, "lr")
    with pytest.raises(TypeError, match="mapping"):
        filt.reset([obs0["image"], obs0["proprio"]])
    with pytest.raises(ValueError, match="no \\['proprio'\\]"):
        filt.reset({"image": obs0["image"]})
    with pytest.raises(TypeError, match=r"obs\['extra'\]"):
        filt.reset({**obs0, "extra": "text"})


def test_the_error_classes_are_value_and_type_errors(run, obs0):
    from latentshield.filters.observation import FilterInputError, FilterInputTypeError

    filt = make_filter(run, "lr")
    with pytest.raises(FilterInputTypeError) as err:
        filt.reset(with_image(obs0, obs0["image"] / 255))
    assert isinstance(err.value, TypeError) and isinstance(err.value, ValueError)
    with pytest.raises(FilterInputError):
        filt.reset(with_proprio(obs0, [math.nan, 0.0]))


@pytest.mark.parametrize("nominal", [[True], np.array(["0.5"]), "0.5", [1 + 0j]])
def test_bool_and_text_nominals_are_refused(run, obs0, nominal):
    filt = make_filter(run, "lr")
    filt.reset(obs0)
    with pytest.raises(TypeError, match="nominal"):
        filt(obs0, nominal)


# ---------------------------------------------------------------------- the wrapper
class FloatImages(gym.ObservationWrapper):
    """An env that hands out images in [0, 1] (a common preprocessing mistake)."""

    def __init__(self, env):
        super().__init__(env)
        self.steps = 0

    def observation(self, observation):
        return {"image": observation["image"].astype(np.float32) / 255,
                "proprio": observation["proprio"]}

    def step(self, action):
        self.steps += 1
        return super().step(action)


def test_wrapper_refuses_an_env_with_float_images_before_stepping_it(run):
    inner = FloatImages(benchmarks.make("dubins-gap", image_size=16))
    env = SafetyFilterWrapper(inner, make_filter(run, "lr"))
    with pytest.raises(TypeError, match=r"obs\['image'\] has dtype float32"):
        env.reset(seed=0)
    assert inner.steps == 0
    plain = SafetyFilterWrapper(benchmarks.make("dubins-gap", image_size=16),
                                NoFilter(1, image_size=16, proprio_dim=2))
    plain.reset(seed=0)
    plain.step(NOMINAL)  # a well-behaved env still runs


def test_no_filter_with_sizes_checks_them(obs0):
    filt = NoFilter(1, image_size=32, proprio_dim=2)
    with pytest.raises(ValueError, match=r"obs\['image'\] must be uint8 of shape \(32, 32, 3\)"):
        filt.reset(obs0)


# ---------------------------------------------------------------------- constraints
def test_constraint_size_mismatch_is_refused_where_it_enters(run, obs0):
    wm, critic, actor = run.world_model, run.cond["critic"], run.cond["actor"]
    with pytest.raises(ValueError, match=r"C=3 values but the critic and actor expect C=4"):
        ConstraintConditionedFilter(wm, critic, actor, constraint=np.zeros(3), delta=0.0)
    filt = ConstraintConditionedFilter(wm, critic, actor, constraint=np.ones(C), delta=0.0)
    with pytest.raises(ValueError, match=r"C=5 values but the critic and actor expect C=4"):
        filt.set_constraint(np.zeros(5), delta=0.1)
    assert filt.constraint.tolist() == [1.0] * C and filt.delta == 0.0  # unchanged
    filt.reset(obs0)
    action, _ = filt(obs0, NOMINAL)
    assert np.isfinite(action).all()


def test_unconditioned_critic_refuses_a_constraint_and_conditioned_needs_one(run):
    wm = run.world_model
    with pytest.raises(ValueError, match=r"C=2 values but the critic and actor expect C=0"):
        LeastRestrictiveFilter(wm, run.critic, run.actor, eps=0.0, constraint=[0.0, 0.0])
    with pytest.raises(ValueError, match=r"expect a constraint embedding of size C=4, got none"):
        LeastRestrictiveFilter(wm, run.cond["critic"], run.cond["actor"], eps=0.0)


def test_constraint_image_and_bad_dtypes_are_refused(run, obs0):
    wm, critic, actor = run.world_model, run.cond["critic"], run.cond["actor"]
    with pytest.raises(TypeError, match=r"constraint has the shape of an image.*encode"):
        ConstraintConditionedFilter(wm, critic, actor, constraint=obs0["image"], delta=0.0)
    with pytest.raises(TypeError, match=r"constraint has the shape of an image"):
        ConstraintConditionedFilter(wm, critic, actor,
                                    constraint=obs0["image"].astype(np.float32) / 255,
                                    delta=0.0)
    with pytest.raises(TypeError, match="constraint must be a real-valued"):
        ConstraintConditionedFilter(wm, critic, actor, constraint=np.ones(C, bool), delta=0.0)
    with pytest.raises(ValueError, match="constraint must be finite"):
        ConstraintConditionedFilter(wm, critic, actor, constraint=[0, 0, math.nan, 0],
                                    delta=0.0)


@pytest.mark.parametrize("row", ROWS[1:])
def test_an_image_of_another_size_than_the_world_model_reads_is_refused(run, obs0, row):
    filt = make_filter(run, row)
    s = run.world_model.image_size
    big = np.zeros((2 * s, 2 * s, 3), np.uint8)
    with pytest.raises(FilterInputError, match=rf"obs\['image'\].*\({s}, {s}, 3\)"):
        filt.reset(with_image(obs0, big))
    filt.reset(obs0)
    with pytest.raises(FilterInputError, match=r"obs\['image'\]"):
        filt(with_image(obs0, big), np.zeros(filt.action_dim, np.float32))
