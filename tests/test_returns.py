"""Return arithmetic on hand-computed cases."""

import numpy as np
import pytest

from lerobot_wcm.data.returns import ReturnDefinition, compute_returns, discounted_returns, episode_rewards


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
