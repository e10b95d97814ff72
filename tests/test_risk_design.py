"""tailq risk's dominating-point proposal: design points and estimates of known events."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from conftest import FIXTURES, run_cli
from test_risk import TINY_STUDY, _path

from tailq.risk.design import cover_masks, design_point, flatten, prune, scaled, unflatten
from tailq.risk.estimate import estimate
from tailq.risk.proposal import Proposal, log_weights, mixture_log_weights
from tailq.risk.sampler import Batch, MeanPath
from tailq.risk.tuning import mixture_update
from tailq.rollout.processes import LevelProcess

ROOT = FIXTURES.parent.parent
K, W = 10, 2  # steps; windows: t = 1 … 5 and 6 … 9 (z_0 = u_0 at ρ = 0)
RELEVANT = {"u0": True, "eta": False, "eps": True}


def _tail(x: float) -> float:
    """1 − Φ(x), accurate far in the tail (an independent formula: erfc)."""
    return 0.5 * math.erfc(x / math.sqrt(2.0))


def _event(cs: np.ndarray, a: np.ndarray):
    """Scenario s's event: a · (u_0, Σ ε_t over window 0, over window 1) ≥ c_s at ρ = 0,
    style 0 (the innovations themselves: the levels are clipped at 1e-6 from 0 and 1, their
    normal scores at ±4.75); its severity c_s minus the left side. Returns the mean-path run
    of the design search and a sampler."""

    def sums(process, n: int) -> np.ndarray:
        _path(process, n, K)  # draw the K levels
        return np.c_[process.x_u0, process.eps_sum] @ a  # (n,)

    def mean_paths(theta: np.ndarray, scenario: np.ndarray):
        proposal = unflatten(theta, 1, W)
        n = len(scenario)
        shift = proposal.shift(np.arange(n), K, np.random.default_rng(0))
        process = MeanPath(np.full(n, 0.5), 0.0, 0.0, 0, shift=shift)
        sev = cs[scenario] - sums(process, n)
        return sev, sev <= 0, process.log_ratio.copy()

    def sample(proposal: Proposal, scenario: np.ndarray, seed: int):
        n, rng = len(scenario), np.random.default_rng(seed)
        shift = proposal.shift(scenario, K, rng)
        process = LevelProcess(np.full(n, 0.5), 0.0, 0.0, int(rng.integers(2**32)), shift=shift)
        hit = sums(process, n) >= cs[scenario]
        return hit, log_weights(process.log_ratio, 1, proposal.defensive)

    return mean_paths, sample


def _search(mean_paths, s_n: int, seed: int = 0, start: Proposal | None = None, refine: int = 4):
    return design_point(
        mean_paths,
        s_n,
        1,
        W,
        K,
        candidates=24,
        rounds=3,
        bisections=10,
        refine=refine,
        elite=0.2,
        max_shift=4.0,
        relevant=RELEVANT,
        learned=np.array([True]),
        start=Proposal.naturalistic(s_n, 1, W) if start is None else start,
        seed=seed,
    )


def test_the_design_point_of_a_sum_is_its_nearest_point_and_the_estimate_is_exact():
    """P(u_0 + ε_1 + … + ε_9 ≥ c) = 1 − Φ(c / √10); the nearest event point has every
    innovation at c / 10 (cost c² / 20), p ≈ 1e-21 and 2e-12: plain Monte Carlo sees no
    event."""
    cs, n = np.array([30.0, 22.0]), 4000
    a = np.ones(3)
    mean_paths, sample = _event(cs, a)
    tuned = _search(mean_paths, 2)
    theta = flatten(tuned.proposal)  # (S, 2 + W): u_0, η, ε per window
    for s, c in enumerate(cs):
        np.testing.assert_allclose(theta[s, [0, 2, 3]], c / K, atol=0.1)
        assert tuned.cost[s] == pytest.approx(c**2 / (2 * K), rel=0.02)
    assert theta[:, 1].tolist() == [0.0, 0.0]  # η does not move the levels at style 0
    scenario = np.repeat(np.arange(2), n)
    plain, _ = sample(Proposal.naturalistic(2, 1, W), scenario, 1)
    proposal = Proposal(tuned.proposal.u0, tuned.proposal.eta, tuned.proposal.eps, 0.1)
    hit, log_w = sample(proposal, scenario, 2)
    assert not plain.any() and hit.mean() > 0.3  # the search raised the event rate
    res = estimate(
        pd.DataFrame({"scenario": scenario, "log_w": log_w, "event": hit}),
        np.full(2, tuned.rollouts / 2),
        0.1,
        0,
        0,
    )
    for row, c in zip(res["per_scenario"], cs, strict=True):
        truth = _tail(c / math.sqrt(K))
        assert abs(row["estimate"] - truth) < 4 * np.sqrt(row["variance"]), (row, truth)
        assert row["rel_half_width"] < 0.15
        assert row["acceleration"] > 1e8


def test_the_design_point_pushes_only_where_the_event_looks():
    """An event on the second window's innovations alone (t = 6 … 9): its nearest point
    shifts them by c / 4 and leaves u_0 and the first window at 0; the stressed start
    (every shift alike) would pay for all ten."""
    c = 12.0
    a = np.array([0.0, 0.0, 1.0])
    mean_paths, sample = _event(np.array([c]), a)
    start = Proposal.stressed(1, 1, W, 1.0, 0.0, 0.0, np.array([True]))
    tuned = _search(mean_paths, 1, seed=3, start=start)
    theta = flatten(tuned.proposal)[0]
    np.testing.assert_allclose(theta[[0, 2]], 0.0, atol=0.3)
    assert theta[3] == pytest.approx(c / 4, abs=0.1)
    assert tuned.cost[0] == pytest.approx(c**2 / 8, rel=0.05)
    n = 4000
    hit, log_w = sample(
        Proposal(tuned.proposal.u0, tuned.proposal.eta, tuned.proposal.eps, 0.1),
        np.zeros(n, np.int64),
        5,
    )
    y = np.where(hit, np.exp(log_w), 0.0)
    half = 1.96 * y.std(ddof=1) / np.sqrt(n)
    assert abs(y.mean() - _tail(c / 2)) < 2 * half and half / y.mean() < 0.15


def test_a_mixture_of_two_design_points_estimates_an_event_with_two_failure_points():
    """Either window's sum large: p = 1 − (1 − Φ̄(c0 / √5)) (1 − Φ̄(c1 / 2)), two failure
    points of nearly equal cost (14.4, 12.5); the mixture of both, with weights from the
    sufficient statistics, estimates p; with J = 1 those weights are the process's own."""
    c0, c1, n = 12.0, 10.0, 6000
    theta = np.array([[0.0, 0.0, c0 / 5, 0.0], [0.0, 0.0, 0.0, c1 / 4]])  # (J, 2 + W)
    one = unflatten(theta, 1, W, 0.1)
    mix = Proposal(one.u0, one.eta, one.eps, 0.1, components=2)
    rng = np.random.default_rng(4)
    shift = mix.shift(np.zeros(n, np.int64), K, rng)
    process = LevelProcess(np.full(n, 0.5), 0.0, 0.0, 5, shift=shift)
    _path(process, n, K)
    sums = process.eps_sum  # (n, W)
    hit = (sums[:, 0] >= c0) | (sums[:, 1] >= c1)
    stats = (
        process.x_u0[:, None],
        process.x_eta[:, None],
        sums[:, None],
        process.eps_count[:, None],
    )
    log_w = mixture_log_weights(mix, np.zeros(n, np.int64), np.array([True]), *stats)
    y = np.where(hit, np.exp(log_w), 0.0)
    truth = 1 - (1 - _tail(c0 / math.sqrt(5))) * (1 - _tail(c1 / 2))
    sd = y.std(ddof=1) / np.sqrt(n)
    assert abs(y.mean() - truth) < 4 * sd and 1.96 * sd / truth < 0.1
    assert hit.mean() > 0.3
    single = Proposal(one.u0[:1], one.eta[:1], one.eps[:1], 0.1)
    shift = single.shift(np.zeros(n, np.int64), K, rng)
    process = LevelProcess(np.full(n, 0.5), 0.0, 0.0, 6, shift=shift)
    _path(process, n, K)
    stats = (
        process.x_u0[:, None],
        process.x_eta[:, None],
        process.eps_sum[:, None],
        process.eps_count[:, None],
    )
    np.testing.assert_allclose(
        mixture_log_weights(single, np.zeros(n, np.int64), np.array([True]), *stats),
        log_weights(process.log_ratio, 1, 0.1),
        rtol=1e-12,
    )


def test_the_drawn_u0_is_kept_while_the_process_moves_on():
    """x_u0 is the draw of u_0 (the start's normal score at style 0), not the AR state u_t
    it once shared its array with (which the cross-entropy update then averaged)."""
    n = 200
    shift = unflatten(np.tile([0.5, 0.0, 0.2, 0.2], (n, 1)), 1, W).shift(
        np.arange(n), K, np.random.default_rng(0)
    )
    process = LevelProcess(np.full(n, 0.5), 0.9, 0.0, 7, shift=shift)
    z = _path(process, n, K)
    np.testing.assert_allclose(process.x_u0, z[:, 0], atol=1e-6)
    assert np.abs(z[:, -1] - z[:, 0]).max() > 0.1  # the state did move on


def test_a_scenario_without_an_event_point_keeps_the_naturalistic_law_and_every_rollout_counts():
    mean_paths, _ = _event(np.array([10.0, 100.0]), np.ones(3))  # 100 > 10 × max_shift
    ran = []

    def counted(theta, scenario):
        ran.append(len(scenario))
        return mean_paths(theta, scenario)

    tuned = _search(counted, 2)
    assert np.isfinite(tuned.cost[0]) and tuned.cost[1] == np.inf
    assert (flatten(tuned.proposal)[1] == 0).all()
    assert tuned.events > 0 and tuned.rollouts == sum(ran)


@pytest.mark.parametrize(
    "override, message",
    [
        ("risk.method=cem", "risk.method"),
        ("risk.design_candidates=1", "risk.design_candidates"),
        ("risk.design_bisections=0", "risk.design_bisections"),
        ("risk.design_points=0", "risk.design_points=0: must be >= 1"),
        ("risk.scales=[0.5,0]", "risk.scales"),
        ("risk.scales=[]", "risk.scales"),
        ("risk.cover_candidates=1", "risk.cover_candidates"),
        ("risk.refit=-1", "risk.refit"),
    ],
)
def test_bad_design_settings_are_one_line_exit_2(override, message, tmp_path):
    proc = run_cli(
        "risk",
        "run=nowhere",
        f"paths.root={tmp_path}",
        *TINY_STUDY,
        override,
        cwd=ROOT,
        check=False,
    )
    assert proc.returncode == 2, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and message in proc.stderr


def _mixture_sample(mix: Proposal, n: int, seed: int, event) -> tuple[np.ndarray, np.ndarray]:
    """n rollouts of scenario 0 of the toy from a mixture: the event and the exact mixture
    log weights from the sufficient statistics."""
    rng = np.random.default_rng(seed)
    shift = mix.shift(np.zeros(n, np.int64), K, rng)
    process = LevelProcess(np.full(n, 0.5), 0.0, 0.0, int(rng.integers(2**32)), shift=shift)
    _path(process, n, K)
    stats = (
        process.x_u0[:, None],
        process.x_eta[:, None],
        process.eps_sum[:, None],
        process.eps_count[:, None],
    )
    log_w = mixture_log_weights(mix, np.zeros(n, np.int64), np.array([True]), *stats)
    return event(process.x_u0, process.eps_sum), log_w


def test_covering_searches_find_each_failure_point_and_the_scaled_mixture_is_exact():
    """Three windows (4, 3 and 2 draws of ε); the event: window 0's sum ≥ 10 or window 2's ≥ 7,
    two failure points of nearly equal cost (12.5, 12.25). The covering searches (per
    window pair) find both; their mixture, each point also at 0.8 of its shift, estimates
    p = 1 − (1 − Φ̄(10 / 2)) (1 − Φ̄(7 / √2)) with exact weights."""
    w_n, c0, c2 = 3, 10.0, 7.0
    rel, learned = RELEVANT, np.array([True])

    def mean_paths(theta: np.ndarray, scenario: np.ndarray):
        proposal = unflatten(theta, 1, w_n)
        shift = proposal.shift(np.arange(len(scenario)), K, np.random.default_rng(0))
        process = MeanPath(np.full(len(scenario), 0.5), 0.0, 0.0, 0, shift=shift)
        _path(process, len(scenario), K)
        sev = np.minimum(c0 - process.eps_sum[:, 0], c2 - process.eps_sum[:, 2])
        return sev, sev <= 0, process.log_ratio.copy()

    masks = cover_masks(1, w_n, rel, learned)
    assert masks.astype(int).tolist() == [[1, 0, 1, 1, 0], [0, 0, 0, 1, 1], [0, 0, 0, 0, 1]]
    tuned = design_point(
        mean_paths,
        len(masks),
        1,
        w_n,
        K,
        candidates=8,
        rounds=2,
        bisections=12,
        refine=3,
        elite=0.25,
        max_shift=4.0,
        relevant=rel,
        learned=learned,
        start=Proposal.naturalistic(len(masks), 1, w_n),
        seed=0,
        masks=masks,
    )
    assert tuned.cost == pytest.approx([c0**2 / 8, c2**2 / 4, c2**2 / 4], rel=0.03)
    theta = flatten(tuned.proposal)
    assert not theta[0, 3:].any() and not theta[1:, :4].any()  # each in its own shifts
    theta, kept = prune(theta[None], np.array([tuned.cost]), 6.0)
    assert kept.all()
    theta = scaled(theta, [0.8, 1.0])[0]  # (6, P)
    mix = Proposal(*vars(unflatten(theta, 1, w_n, 0.1)).values())
    mix.components = len(theta)
    n = 8000

    def event(_, sums):
        return (sums[:, 0] >= c0) | (sums[:, 2] >= c2)

    hit, log_w = _mixture_sample(mix, n, 3, event)
    y = np.where(hit, np.exp(log_w), 0.0)
    truth = 1 - (1 - _tail(c0 / 2)) * (1 - _tail(c2 / math.sqrt(2)))
    sd = y.std(ddof=1) / np.sqrt(n)
    assert abs(y.mean() - truth) < 4 * sd and 1.96 * sd / truth < 0.1, (y.mean(), truth, sd)


def test_the_refit_moves_a_component_to_the_conditional_mean_given_the_event():
    """P(u_0 + ε_1 + … + ε_9 ≥ c): given the event every innovation has the mean
    φ(β) / Φ̄(β) / √10, β = c / √10 (1.275 at c = 12), a little beyond the design point's
    c / 10; one refit step from the design point lands there (the weights make it the
    naturalistic law's conditional mean, not the proposal's, 1.45). A second component that
    sees no event keeps its mean."""
    c, n = 12.0, 40000
    theta = np.array([[c / K, 0.0, c / K, c / K], [-1.0, 0.0, -1.0, -1.0]])
    mix = Proposal(*vars(unflatten(theta, 1, W, 0.1)).values())
    mix.components = 2
    rng = np.random.default_rng(8)
    shift = mix.shift(np.zeros(n, np.int64), K, rng)
    process = LevelProcess(np.full(n, 0.5), 0.0, 0.0, 9, shift=shift)
    _path(process, n, K)
    hit = process.x_u0 + process.eps_sum.sum(axis=1) >= c
    stats = (
        process.x_u0[:, None],
        process.x_eta[:, None],
        process.eps_sum[:, None],
        process.eps_count[:, None],
    )
    batch = Batch(
        scenario=np.zeros(n, np.int64),
        log_w=mixture_log_weights(mix, np.zeros(n, np.int64), np.array([True]), *stats),
        severity=np.zeros(n),
        event=hit,
        log_density=np.zeros(n),
        x_u0=stats[0],
        x_eta=stats[1],
        eps_sum=stats[2],
        eps_count=stats[3],
        levels=np.empty(0),
        rollouts=None,
        event_level=0.0,
    )
    new, ess = mixture_update(mix, batch, RELEVANT, np.array([True]), 4.0, 10.0)
    beta = c / math.sqrt(K)
    truth = math.exp(-0.5 * beta**2) / math.sqrt(2 * math.pi) / _tail(beta) / math.sqrt(K)
    moved = flatten(new)[0]
    np.testing.assert_allclose(moved[[0, 2, 3]], truth, atol=0.03)
    assert moved[1] == 0.0 and ess[0] > 1000 and ess[1] < 10
    np.testing.assert_array_equal(flatten(new)[1], theta[1])  # no event: kept
    assert new.components == 2 and new.defensive == 0.1
