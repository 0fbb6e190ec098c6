"""Algorithm 1 (thesis 3.1.1): the statistics of the random policy over many draws."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from worldmodels.data.random_policy import RandomPolicy, generate_action

DOOM = dict(low=[0, 0], high=[1, 1])
CAR = dict(low=[-1, 0, 0], high=[1, 1, 1])


def fresh_draws(n: int, seed: int = 0, **kwargs) -> list[tuple]:
    """n actions drawn without a previous action (so never a repeat)."""
    rng = np.random.default_rng(seed)
    low, high = np.array(kwargs.pop("low")), np.array(kwargs.pop("high"))
    return [tuple(generate_action(low, high, None, rng, **kwargs)) for _ in range(n)]


def test_repeats_the_previous_action_nine_times_in_ten():
    policy = RandomPolicy(**CAR, rng=np.random.default_rng(1), force_actions=True)
    actions = [policy() for _ in range(20_000)]
    repeats = sum(a is b for a, b in zip(actions, actions[1:], strict=False))
    # Binomial(19999, 0.9): sd is about 42, so 0.9 +- 0.01 is a 5-sigma band.
    assert abs(repeats / (len(actions) - 1) - 0.9) < 0.01


def test_repeat_probability_is_a_setting():
    policy = RandomPolicy(**CAR, rng=np.random.default_rng(2), force_actions=True, repeat_probability=0.0)
    actions = [policy() for _ in range(2_000)]
    assert not any(a is b for a, b in zip(actions, actions[1:], strict=False))


def test_balance_makes_no_action_as_likely_as_left_and_right():
    counts = Counter(fresh_draws(30_000, balance_no_actions=True, **DOOM))
    total = sum(counts.values())
    no_action = (counts[(0.0, 0.0)] + counts[(1.0, 1.0)]) / total
    left, right = counts[(1.0, 0.0)] / total, counts[(0.0, 1.0)] / total
    for share in (no_action, left, right):
        assert abs(share - 1 / 3) < 0.015  # sd of a share is about 0.0027
    # [0, 0] and [1, 1] split "no action" evenly.
    assert abs(counts[(0.0, 0.0)] - counts[(1.0, 1.0)]) / total < 0.015


def test_without_balance_no_action_is_half_of_the_draws():
    counts = Counter(fresh_draws(20_000, **DOOM))
    no_action = (counts[(0.0, 0.0)] + counts[(1.0, 1.0)]) / sum(counts.values())
    assert abs(no_action - 0.5) < 0.02


def test_forced_actions_are_never_all_zero_and_cover_every_value():
    draws = np.array(fresh_draws(20_000, force_actions=True, **CAR))
    assert draws.any(axis=1).all()
    assert set(draws[:, 0]) == {-1.0, 0.0, 1.0}
    assert set(draws[:, 1]) == {0.0, 1.0} and set(draws[:, 2]) == {0.0, 1.0}
    # Uniform over the 3*2*2 - 1 = 11 non-zero combinations.
    counts = Counter(map(tuple, draws))
    assert len(counts) == 11
    assert max(counts.values()) / min(counts.values()) < 1.25


def test_unforced_car_actions_include_all_zero():
    draws = np.array(fresh_draws(5_000, **CAR))
    assert (~draws.any(axis=1)).any()


def test_actions_are_float32_of_the_action_size():
    action = generate_action(np.array([-1, 0, 0]), np.array([1, 1, 1]), None, np.random.default_rng(0))
    assert action.dtype == np.float32 and action.shape == (3,)


def test_same_seed_same_actions():
    def run(seed):
        policy = RandomPolicy(**DOOM, rng=np.random.default_rng(seed), balance_no_actions=True)
        return np.array([policy() for _ in range(500)])

    assert (run(7) == run(7)).all()
    assert (run(7) != run(8)).any()


def test_bad_bounds_are_refused():
    with pytest.raises(ValueError, match="bounds"):
        RandomPolicy([1, 0], [0, 1], np.random.default_rng(0))


def test_a_single_discrete_action_draws_every_value_uniformly():
    counts = Counter(fresh_draws(12_000, low=[0], high=[5]))
    assert sorted(counts) == [(float(v),) for v in range(6)]
    assert max(counts.values()) / min(counts.values()) < 1.15  # about 2,000 each
