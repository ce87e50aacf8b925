"""The steering diagnostics' counting, on hand-made curvature bins and logits."""
import numpy as np
import pytest

from dap_train.eval.open_loop.steering import steering_stats, straight_mass


def test_turns_signs_and_false_turns_are_counted_per_step():
    z = 5
    # Scene 0: target left, left, straight, right; scene 1: straight, right, right, straight.
    target = np.array([[7, 6, 5, 2], [5, 3, 1, 5]])
    pred = np.array([[8, 5, 5, 9], [6, 4, 4, 5]])
    r = steering_stats(pred, target, z)
    assert r["steps"] == 8 and r["target_turn"] == pytest.approx(5 / 8)
    assert r["greedy_turn"] == pytest.approx(5 / 8)
    # Turning targets: (0,0) left/left ok, (0,1) left/straight miss, (0,3) right/left miss,
    # (1,1) right/right ok, (1,2) right/right ok.
    assert r["sign_agree"] == pytest.approx(3 / 5)
    # Step 1: only scene 0's target turns, and the decode agrees.
    assert r["first_sign_agree"] == 1.0
    # Straight targets: (0,2) straight, (1,0) left (a false turn), (1,3) straight.
    assert r["false_turn"] == pytest.approx(1 / 3)


def test_no_turning_target_gives_none_not_nan():
    r = steering_stats(np.full((2, 3), 4), np.full((2, 3), 4), 4)
    assert r["sign_agree"] is None and r["first_sign_agree"] is None and r["false_turn"] == 0.0
    with pytest.raises(ValueError, match="must both be"):
        steering_stats(np.zeros((2, 3)), np.zeros((3, 2)), 0)


def test_straight_mass_sums_the_zero_bin_over_the_accelerations():
    n_kappa, n_accel, zero = 3, 2, 1
    p = np.array([0.1, 0.1, 0.3, 0.2, 0.2, 0.1])  # token = iκ·n_accel + ia; bin 1 holds 0.3 + 0.2
    m = straight_mass(np.log(p)[None, None, :] + 7.0, n_kappa, n_accel, zero)
    assert m.shape == (1, 1) and m[0, 0] == pytest.approx(0.5)
