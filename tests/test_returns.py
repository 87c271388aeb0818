"""Return arithmetic on hand-computed cases."""

import math

import numpy as np
import pytest

from lerobot_wcm.data.returns import (
    ReturnDefinition,
    check_same_definition,
    compute_returns,
    discounted_returns,
    episode_rewards,
)


def test_success_rewards_and_returns():
    r = episode_rewards(4, success=True, c_fail=10)
    assert r.tolist() == [-1, -1, -1, 0]
    assert discounted_returns(r, 1.0).tolist() == [-3, -2, -1, 0]


def test_failure_rewards_and_returns():
    r = episode_rewards(3, success=False, c_fail=10)
    assert r.tolist() == [-1, -1, -10]
    assert discounted_returns(r, 1.0).tolist() == [-12, -11, -10]


def test_discounted_returns_gamma_below_one():
    r = episode_rewards(3, success=False, c_fail=10)
    # G_2 = -10, G_1 = -1 + 0.5 * -10 = -6, G_0 = -1 + 0.5 * -6 = -4
    assert discounted_returns(r, 0.5).tolist() == [-4, -6, -10]


def test_global_normalisation_maps_extremes_to_minus_one_and_one():
    lengths = {0: 4, 1: 3}
    labelled, rd = compute_returns(lengths, {0: True, 1: False}, {0: "a", 1: "b"}, gamma=1.0, c_fail=10)
    # raw returns: ep0 [-3, -2, -1, 0], ep1 [-12, -11, -10]; global min -12, max 0
    assert rd.raw_min == {"a": -12, "b": -12} and rd.raw_max == {"a": 0, "b": 0}
    np.testing.assert_allclose(labelled[0]["return"], [2 * (-3 + 12) / 12 - 1, 2 * 10 / 12 - 1, 2 * 11 / 12 - 1, 1.0])
    np.testing.assert_allclose(labelled[1]["return"], [-1.0, 2 * 1 / 12 - 1, 2 * 2 / 12 - 1])
    np.testing.assert_allclose(rd.denormalize(labelled[1]["return"], "b"), [-12, -11, -10])


def test_task_normalisation_uses_each_tasks_own_range():
    lengths = {0: 4, 1: 3, 2: 2}
    success = {0: True, 1: False, 2: True}
    labelled, rd = compute_returns(lengths, success, {0: "a", 1: "a", 2: "b"}, c_fail=10, normalization="task")
    assert (rd.raw_min["a"], rd.raw_max["a"]) == (-12, 0)
    assert (rd.raw_min["b"], rd.raw_max["b"]) == (-1, 0)  # task b: only ep2, raw [-1, 0]
    np.testing.assert_allclose(labelled[2]["return"], [-1.0, 1.0])


def test_default_c_fail_is_the_longest_episode_of_the_task():
    _, rd = compute_returns({0: 5, 1: 9, 2: 3}, {0: True, 1: False, 2: False}, {0: "a", 1: "a", 2: "b"})
    assert rd.c_fail == {"a": 9.0, "b": 3.0}


@pytest.mark.parametrize("kwargs", [{"normalization": "episode"}, {"gamma": 0.0}, {"gamma": 1.5}])
def test_bad_settings_raise(kwargs):
    with pytest.raises(ValueError):
        ReturnDefinition(**kwargs)


def test_unknown_task_has_a_clear_error():
    rd = ReturnDefinition(raw_min={"a": -1.0}, raw_max={"a": 0.0}, c_fail={"a": 1.0})
    with pytest.raises(KeyError, match="label-returns"):
        rd.normalize(np.zeros(2), "b")


@pytest.mark.parametrize("c_fail", [-50.0, -1e-9, math.nan, math.inf, -math.inf])
def test_bad_c_fail_is_refused(c_fail):
    # B4: -50 used to give raw_max = +50 (failures ranked above successes); NaN made every return NaN.
    with pytest.raises(ValueError, match=r"c_fail must be a finite number >= 0.*--c_fail="):
        compute_returns({0: 3, 1: 2}, {0: True, 1: False}, {0: "a", 1: "a"}, c_fail=c_fail)
    with pytest.raises(ValueError, match="c_fail of task 'a'"):
        ReturnDefinition(c_fail={"a": c_fail}, raw_min={"a": -1.0}, raw_max={"a": 0.0})


@pytest.mark.parametrize("gamma", [0.0, -0.5, 1.0 + 1e-9, math.nan, math.inf])
def test_bad_gamma_is_refused_by_compute_returns(gamma):
    with pytest.raises(ValueError, match=r"gamma must be in \(0, 1\].*--gamma="):
        compute_returns({0: 3}, {0: True}, {0: "a"}, gamma=gamma)


def test_zero_c_fail_is_allowed():
    labelled, rd = compute_returns({0: 3, 1: 2}, {0: True, 1: False}, {0: "a", 1: "a"}, c_fail=0)
    assert rd.c_fail == {"a": 0.0}
    assert labelled[1]["reward"].tolist() == [-1.0, 0.0]


def _definition(**kw) -> ReturnDefinition:
    d = {"gamma": 0.99, "normalization": "task", "c_fail": {"a": 60.0, "b": 40.0}, "raw_min": {"a": -119.0, "b": -79.0}, "raw_max": {"a": 0.0, "b": -1.5}}
    return ReturnDefinition(**(d | kw))


def test_same_definition_passes_within_a_relative_tolerance():
    critic = _definition()
    check_same_definition(_definition(), critic)
    check_same_definition(_definition(gamma=0.99 * (1 + 1e-9), raw_min={"a": -119.0 * (1 + 1e-9), "b": -79.0}), critic)
    # A dataset that holds a subset of the critic's tasks, with the same constants, is consistent.
    check_same_definition(_definition(c_fail={"a": 60.0}, raw_min={"a": -119.0}, raw_max={"a": 0.0}), critic)


@pytest.mark.parametrize(
    ("change", "line"),
    [
        ({"gamma": 1.0}, "gamma: dataset 1.0, critic 0.99"),
        ({"gamma": 0.99 * (1 + 1e-5)}, "gamma: dataset 0.9900"),
        ({"normalization": "global"}, "normalization: dataset 'global', critic 'task'"),
        ({"c_fail": {"a": 300.0, "b": 40.0}}, "c_fail['a']: dataset 300.0, critic 60.0"),
        ({"raw_min": {"a": -119.0, "b": -80.0}}, "raw_min['b']: dataset -80.0, critic -79.0"),
        ({"raw_max": {"a": 1e-3, "b": -1.5}}, "raw_max['a']: dataset 0.001, critic 0.0"),
        ({"c_fail": {"c": 1.0}, "raw_min": {"c": -1.0}, "raw_max": {"c": 0.0}}, "tasks: the dataset has ['c']"),
    ],
)
def test_a_different_definition_is_refused_naming_both_values_and_the_fix(change, line):
    with pytest.raises(ValueError) as e:
        check_same_definition(_definition(**change), _definition(), dataset="dataset D", critic="critic C")
    msg = str(e.value)
    assert line in msg
    assert "dataset D" in msg and "critic C" in msg
    assert "retrain the critic" in msg and "label-returns --gamma=0.99 --normalization=task" in msg
    # Exactly the differing fields are listed.
    assert sum(s.startswith("  ") for s in msg.splitlines()) == 1


def test_missing_definitions_are_refused():
    with pytest.raises(ValueError, match="wcm_returns.json.*label it first"):
        check_same_definition(None, _definition())
    with pytest.raises(ValueError, match="critic has no return definition"):
        check_same_definition(_definition(), None)
