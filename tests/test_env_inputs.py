"""Inputs the Dubins benchmark used to accept although wrong (issue 18, point 8): text and bool
actions in `step`, text for a bool spec field in `make`, non-finite spec numbers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from latentshield import benchmarks
from latentshield.benchmarks.dubins.spec import DubinsSpec


@pytest.mark.parametrize("action", ["0.5", b"0.5", ["0.5"], np.array(["0.5"]), True, [True],
                                    np.array([False]), torch.tensor([True]), [1 + 0j], [None],
                                    {"turn": 0.5}])
def test_text_bool_and_other_non_numbers_are_refused_by_step(action):
    env = benchmarks.make("dubins-gap", image_size=16)
    env.reset(seed=0)
    before = env.state
    with pytest.raises(TypeError, match="action must be"):
        env.step(action)
    np.testing.assert_array_equal(env.state, before)  # nothing happened


@pytest.mark.parametrize("action", [[0.5], np.array([0.5], np.float32), np.float64(-0.25), 1,
                                    [0], torch.tensor([0.5])])
def test_numbers_are_still_accepted_by_step(action):
    env = benchmarks.make("dubins-gap", image_size=16)
    env.reset(seed=0)
    env.step(action)


@pytest.mark.parametrize("value", ["False", "True", 0, 1, None, "no"])
@pytest.mark.parametrize("field", ["terminate_on_failure", "show_obstacles",
                                   "fail_outside_bounds"])
def test_bool_fields_need_a_bool(field, value):
    with pytest.raises(TypeError, match=f"{field} must be a bool"):
        benchmarks.make("dubins-gap", **{field: value})
    with pytest.raises(ValueError):  # also a ValueError, as every refused field value
        benchmarks.spec("dubins-gap", **{field: value})


def test_terminate_on_failure_text_false_is_not_true():
    # issue 18: make(terminate_on_failure="False") was treated as true
    with pytest.raises(TypeError, match=r"terminate_on_failure must be a bool.*'False' \(str\)"):
        benchmarks.make("dubins-gap", terminate_on_failure="False")
    env = benchmarks.make("dubins-gap", terminate_on_failure=np.bool_(False))
    assert env.spec_.terminate_on_failure is False


@pytest.mark.parametrize("field, value", [
    ("goal_x", math.nan), ("goal_x", math.inf), ("goal_x", -math.inf),
    ("dt", math.nan), ("speed", math.inf), ("goal_radius", math.nan),
    ("constraint_radius", math.inf), ("car_length", math.nan),
    ("bounds", (math.nan, 1.0)), ("goal_y_range", (-0.5, math.inf)),
    ("init_theta", (-math.inf, 0.0)), ("constraint", (math.nan, 0.0)),
    ("obstacles", ((0.0, math.nan, 0.5),)), ("obstacles", ({"cx": 0.0, "cy": 0.0, "r": math.inf},)),
])
def test_non_finite_spec_numbers_are_value_errors(field, value):
    with pytest.raises(ValueError, match=field if field != "obstacles" else "Circle"):
        benchmarks.make("dubins-gap", **{field: value})


@pytest.mark.parametrize("field, value", [
    ("goal_x", "1.3"), ("dt", "0.1"), ("max_steps", True), ("max_steps", 10.0),
    ("image_size", True), ("version", False), ("bounds", "12"), ("bounds", (True, 2.0)),
    ("goal_y_range", (-0.5, "0.5")), ("obstacles", ((0.0, 0.0, True),)), ("name", 3),
])
def test_wrong_types_in_spec_fields_are_type_errors(field, value):
    with pytest.raises(TypeError, match=field if field != "obstacles" else "Circle"):
        benchmarks.make("dubins-gap", **{field: value})


def test_numpy_numbers_are_accepted_and_the_spec_stays_json():
    spec = benchmarks.spec("dubins-gap", dt=np.float32(0.05), max_steps=np.int64(20),
                           goal_x=np.float64(1.0), image_size=16)
    assert type(spec.max_steps) is int and type(spec.dt) is float and spec.goal_x == 1.0
    assert DubinsSpec.from_dict(json.loads(json.dumps(spec.to_dict()))) == spec
    for name in benchmarks.names():  # the registered specs are unchanged by the checks
        s = benchmarks.spec(name)
        assert benchmarks.spec_from_dict(json.loads(json.dumps(s.to_dict()))) == s
