"""The dream check: fixed policies dreamed and played for real, and the verdict on the comparison."""

from __future__ import annotations

import numpy as np
import torch

from worldmodels.dream_check import CheckRow, dream_survival, policy_actions, real_survival, verdict
from worldmodels.memory.mdnrnn import MDNRNN


def test_policy_actions_hold_the_buttons_they_name():
    rng = np.random.default_rng(0)
    assert policy_actions("DoomTakeCover", "still", 5, rng).tolist() == [[0, 0]] * 5
    assert policy_actions("DoomTakeCover", "left", 3, rng).tolist() == [[1, 0]] * 3
    assert policy_actions("DoomTakeCover", "right", 3, rng).tolist() == [[0, 1]] * 3
    random = policy_actions("DoomTakeCover", "random", 2000, rng)
    assert random.shape == (2000, 2) and set(map(tuple, random.tolist())) <= {(0, 0), (1, 0), (0, 1), (1, 1)}
    changes = (np.diff(random, axis=0) != 0).any(1).mean()
    assert 0.02 < changes < 0.1  # Algorithm 1 repeats the previous action 9 times in 10
    assert np.array_equal(policy_actions("DoomTakeCover", "random", 50, np.random.default_rng(3)),
                          policy_actions("DoomTakeCover", "random", 50, np.random.default_rng(3)))


def test_dream_survival_counts_the_step_the_done_head_fires():
    torch.manual_seed(0)
    model = MDNRNN(4, 2, 8, 2, predict_done=True).eval()
    actions = np.zeros((30, 3, 2), np.float32)
    z0 = np.zeros((3, 4), np.float32)
    with torch.no_grad():
        model.done.weight.zero_()
        model.done.bias.fill_(10.0)  # done at once
        assert dream_survival(model, z0, actions, 1.0, 0.5, np.random.default_rng(0)).tolist() == [1, 1, 1]
        model.done.bias.fill_(-10.0)  # never done: the cap
        assert dream_survival(model, z0, actions, 1.0, 0.5, np.random.default_rng(0)).tolist() == [30, 30, 30]


def test_real_survival_stops_at_the_cap_and_is_seeded():
    assert real_survival(("DoomTakeCover", "still", 1, 15)) == 15
    first = real_survival(("DoomTakeCover", "random", 4, None))
    assert first == real_survival(("DoomTakeCover", "random", 4, None)) and 30 < first <= 2100


def row(policy, dream, real):
    return CheckRow(policy, dream, 0.0, real, 0.0)


def test_the_verdict_names_an_overstated_or_misranked_dream():
    faithful = [row("still", 170, 160), row("left", 210, 200), row("random", 330, 350)]
    assert verdict(faithful) is None
    lenient = [row("still", 950, 163), row("left", 210, 200), row("random", 330, 350)]
    assert "overstates survival 5.8x for 'still'" in verdict(lenient)
    misranked = [row("still", 300, 160), row("left", 210, 200), row("random", 250, 350)]
    assert "ranks the policies left < random < still" in verdict(misranked)
