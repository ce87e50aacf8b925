import json
import math

import numpy as np
import pytest

from conftest import ROOT
from dap_train.config import ActionSpec
from dap_train.export.fixtures import action_vectors, fixture_config
from dap_train.model.action_tokens import ActionTokenizer, kappa_accel, node_speeds, wrap

DT = 0.5


def arc(radius, speed, n, accel=0.0):
    poses, s = [], 0.0
    for i in range(n):
        t = i * DT
        s = speed * t + 0.5 * accel * t * t
        th = s / radius
        poses.append((radius * math.sin(th), radius * (1 - math.cos(th)), th))
    return poses


def test_wrap_range():
    assert wrap(math.pi) == pytest.approx(math.pi)
    assert wrap(-math.pi) == pytest.approx(math.pi)
    assert wrap(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    for a in np.linspace(-20, 20, 101):
        w = wrap(a)
        assert -math.pi < w <= math.pi
        assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9)


def test_eq3_curvature_and_eq2_acceleration_on_an_arc():
    ka = kappa_accel(arc(50.0, 10.0, 6), DT, 0.5)
    # A chord is slightly shorter than its arc, so κ from chord speeds reads a little high.
    for k, a in ka:
        assert k == pytest.approx(1 / 50.0, rel=2e-3)
        assert abs(a) < 1e-3
    ka = kappa_accel(arc(1e9, 10.0, 6, accel=2.0), DT, 0.5)
    # Trapezoidal node speeds: interior accelerations equal the true one.
    assert [a for _, a in ka[1:-2]] == pytest.approx([2.0] * 3, abs=1e-6)


def test_last_pair_copies_the_one_before():
    ka = kappa_accel(arc(30.0, 8.0, 5, accel=-1.0), DT, 0.5)
    assert ka[-1] == ka[-2]


def test_node_speeds_trapezoidal():
    poses = [(0, 0, 0), (5, 0, 0), (15, 0, 0)]
    assert node_speeds(poses, DT) == pytest.approx([10.0, 15.0, 20.0])


def test_eps_floor_keeps_curvature_finite_at_standstill():
    poses = [(0, 0, 0), (0, 0, 0.1), (0, 0, 0.2)]
    for k, _ in kappa_accel(poses, DT, 0.5):
        assert math.isfinite(k) and k == pytest.approx(0.1 / (DT * 0.5))


def test_curvature_grid_is_finer_around_zero_and_packing_roundtrips():
    spec = ActionSpec()
    edges = spec.kappa_edges()
    widths = np.diff(edges)
    assert widths[len(widths) // 2] < widths[0]
    assert edges == sorted(edges) and edges[0] == -edges[-1]
    tok = ActionTokenizer(spec, DT)
    for s in range(tok.num_tokens):
        k, a = tok.unpack(s)
        assert tok.pack(k, a) == s
    assert tok.pack(10.0, 100.0) == tok.num_tokens - 1
    assert tok.pack(-10.0, -100.0) == 0


def test_detokenize_tokenize_stays_within_bin_quantisation():
    spec = ActionSpec()
    tok = ActionTokenizer(spec, DT)
    rng = np.random.default_rng(0)
    for _ in range(20):
        toks = [int(t) for t in rng.integers(0, tok.num_tokens, 8)]
        pts = tok.detokenize(toks, v0=15.0)
        for t, p in zip(toks, pts):
            k, a = tok.unpack(t)
            assert p["curvature"] == k
            if p["speed"] > 0:
                assert p["acceleration"] == pytest.approx(a)


def test_committed_vectors_match_the_current_code():
    """The shared vectors that the Rust test reads are what this code produces."""
    committed = json.loads((ROOT / "tests/fixtures/action_tokens.json").read_text())
    fresh = action_vectors(fixture_config(), np.random.default_rng(7))
    assert committed["cases"] == json.loads(json.dumps(fresh["cases"]))


def test_centred_grid_has_zero_bins_and_legacy_grid_does_not():
    spec = ActionSpec()
    assert 0.0 in spec.kappa_centers() and 0.0 in spec.accel_centers()
    tok = ActionTokenizer(spec, DT)
    k, a = tok.unpack(tok.pack(0.0, 0.0))
    assert (k, a) == (0.0, 0.0)
    legacy = ActionSpec.legacy()
    assert 0.0 not in legacy.kappa_centers() and 0.0 in legacy.kappa_edges()
    assert fixture_config().actions == legacy  # dap-fixture keeps the grid it was exported with
    edges = spec.kappa_edges()
    assert edges == sorted(edges) and edges[0] == pytest.approx(-edges[-1])


def _fit_error(tok, v0, future, tokens):
    pts = tok.detokenize(tokens, v0)
    return max(math.hypot(p["x"] - f[0], p["y"] - f[1]) for p, f in zip(pts, future))


def test_fit_future_drives_straight_at_constant_speed_with_one_token():
    tok = ActionTokenizer(ActionSpec(), DT)
    future = [(15.0 * DT * (i + 1), 0.0, 0.0, 15.0) for i in range(8)]
    toks = tok.fit_future(15.0, future)
    assert toks == [tok.pack(0.0, 0.0)] * 8
    assert _fit_error(tok, 15.0, future, toks) < 1e-9


def test_fit_future_does_not_accumulate_error_where_eq3_does():
    tok = ActionTokenizer(ActionSpec(), DT)
    rng = np.random.default_rng(3)
    for _ in range(20):
        r = float(rng.uniform(25, 400)) * (1 if rng.random() < 0.5 else -1)
        v0, acc = float(rng.uniform(3, 30)), float(rng.uniform(-1.5, 1.5))
        poses = arc(r, v0, 9, accel=acc)
        future = [(x, y, wrap(th)) for x, y, th in poses[1:]]
        fit = tok.fit_future(v0, future)
        eq3 = tok.tokenize_future(poses[0], future)
        e_fit, e_eq3 = _fit_error(tok, v0, future, fit), _fit_error(tok, v0, future, eq3)
        assert e_fit <= e_eq3 + 1e-9
        assert e_fit < 0.5, (r, v0, acc, e_fit)


def _grid_tokenizer():
    return ActionTokenizer(ActionSpec(), DT)  # the centred grid of the shipped models


def test_expected_token_is_the_quantised_mean_action():
    tok = _grid_tokenizer()
    rng = np.random.default_rng(3)
    logits = rng.normal(0, 2, (64, tok.num_tokens)).astype(np.float32)
    got, _ = tok.expected_tokens(logits)
    for row, t in zip(logits, got):
        p = np.exp(row.astype(np.float64) - row.max())
        p /= p.sum()
        k = sum(p[s] * tok.unpack(s)[0] for s in range(tok.num_tokens))
        a = sum(p[s] * tok.unpack(s)[1] for s in range(tok.num_tokens))
        assert t == tok.pack(k, a)
    # Two equally likely modes, hard left braking and hard right accelerating: the mean is
    # straight on at constant speed, a token with no mass, where argmax picks a mode.
    left, right = tok.pack(-0.1, -3.0), tok.pack(0.1, 3.0)
    two = np.full((1, tok.num_tokens), -1e4, np.float32)
    two[0, [left, right]] = 0.0
    t, m = tok.expected_tokens(two)
    (k1, a1), (k2, a2) = tok.unpack(left), tok.unpack(right)
    assert t[0] == tok.pack((k1 + k2) / 2, (a1 + a2) / 2) and t[0] not in (left, right)
    assert abs(tok.unpack(int(t[0]))[0]) < 0.01 and abs(tok.unpack(int(t[0]))[1]) < 1.0
    assert two[0].argmax() == left
    # A certain distribution: its token, with an infinite margin.
    one = np.full((1, tok.num_tokens), -1e4, np.float32)
    one[0, right] = 0.0
    t, m = tok.expected_tokens(one)
    assert t[0] == right and m[0] > 1e3


def test_expected_token_margin_bounds_what_a_logit_perturbation_can_change():
    """A perturbation of every logit by less than the margin (max-norm) keeps the token; the margin
    is what the parity checks use to tell a near tie from a real difference."""
    tok = _grid_tokenizer()
    rng = np.random.default_rng(11)
    logits = rng.normal(0, 3, (400, tok.num_tokens))
    tokens, margins = tok.expected_tokens(logits)
    checked = 0
    for row, t, m in zip(logits, tokens, margins):
        if not np.isfinite(m) or m > 10:
            continue
        eps = 0.5 * m
        for _ in range(5):
            d = rng.choice([-eps, eps], tok.num_tokens)
            assert tok.expected_tokens((row + d)[None])[0][0] == t
        checked += 1
        # A big enough push towards another bin does change it.
    assert checked > 100
    small = margins[np.isfinite(margins)].min()
    assert small < 0.05, "no row near a bin edge: the bound was not exercised"
