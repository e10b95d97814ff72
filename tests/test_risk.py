"""tailq risk: exact weights, unbiased estimates, cross-entropy tuning, shards, bad inputs."""

from __future__ import annotations

import json
import sys
import types

import numpy as np
import pandas as pd
import pytest
from conftest import FIXTURES, compose, last_output, norm_cdf, run_cli

from tailq.errors import TailqError
from tailq.risk.estimate import Z95, estimate
from tailq.risk.proposal import Proposal, log_weights
from tailq.risk.sampler import Batch
from tailq.risk.tuning import ce_update, cross_entropy
from tailq.rollout.processes import InnovationShift, LevelProcess, normal_scores

ROOT = FIXTURES.parent.parent


def _shift(n: int, steps: int, u0=0.0, eta=0.0, eps=0.0, windows=1, active=True):
    return InnovationShift(
        u0=np.full(n, u0),
        eta=np.full(n, eta),
        eps=np.full((n, windows), eps),
        steps=steps,
        active=np.full(n, active),
    )


def _path(process: LevelProcess, n: int, steps: int) -> np.ndarray:
    """(n, steps) normal scores z_t of every driver's first ``steps`` levels."""
    return np.stack([normal_scores(process.levels(np.arange(n))) for _ in range(steps)], axis=1)


def test_level_process_draws_are_unchanged_and_a_zero_shift_changes_nothing():
    n, steps, rho, style = 500, 6, 0.8, 0.3
    rng = np.random.default_rng(3)  # the process's draws, in its documented order
    eta, u = rng.standard_normal(n), rng.standard_normal(n)
    expected = []
    for k in range(steps):
        eps = rng.standard_normal(n)
        u = u if k == 0 else rho * u + np.sqrt(1 - rho**2) * eps
        expected.append(np.sqrt(style) * eta + np.sqrt(1 - style) * u)
    plain = _path(LevelProcess(np.full(n, 0.5), rho, style, seed=3), n, steps)
    shifted = LevelProcess(np.full(n, 0.5), rho, style, seed=3, shift=_shift(n, steps))
    zero = _path(shifted, n, steps)
    # the levels are clipped to [1e-6, 1 - 1e-6] and go through float64 ndtr / ndtri
    np.testing.assert_allclose(plain, np.stack(expected, axis=1), atol=1e-6)
    np.testing.assert_array_equal(zero, plain)
    np.testing.assert_array_equal(shifted.log_ratio, 0.0)
    assert np.isfinite(shifted.history[:, :steps]).all()
    assert shifted.eps_count.sum() == n * (steps - 1)


@pytest.mark.parametrize("defensive", [0.0, 0.3])
def test_weights_are_exact_for_a_sum_of_innovations(defensive):
    """P(ε_0 + … + ε_{k-1} > c) = 1 - Φ(c / √k) at ρ = 0 (z_t = u_0, then ε_t)."""
    n, k, c = 40_000, 8, 8.0  # p = 2.3e-3
    shift = _shift(n, k, u0=c / k, eps=c / k)
    shift.active = np.random.default_rng(1).random(n) >= defensive
    process = LevelProcess(np.full(n, 0.5), rho=0.0, style=0.0, seed=2, shift=shift)
    total = _path(process, n, k).sum(axis=1)
    y = np.where(total > c, np.exp(log_weights(process.log_ratio, 1, defensive)), 0.0)
    truth = 1 - norm_cdf(c / np.sqrt(k))
    sd = y.std(ddof=1) / np.sqrt(n)
    assert abs(y.mean() - truth) < 4 * sd
    assert sd / truth < 0.05  # the shift made the estimate ~40x more precise than plain MC


def test_weights_are_exact_for_a_level_driven_by_every_innovation():
    """z_t is N(0, 1) at every step whatever ρ and style: P(z_5 > c) = 1 - Φ(c), with u_0, η
    and the ε_t all shifted (two windows)."""
    n, k, c, rho, style = 40_000, 6, 3.0, 0.9, 0.4
    shift = _shift(n, k, u0=1.5, eta=1.5, windows=2)
    shift.eps[:, 1] = 1.0
    process = LevelProcess(np.full(n, 0.5), rho, style, seed=5, shift=shift)
    last = _path(process, n, k)[:, -1]
    y = np.where(last > c, np.exp(-process.log_ratio), 0.0)
    truth = 1 - norm_cdf(c)
    assert abs(y.mean() - truth) < 4 * y.std(ddof=1) / np.sqrt(n)


@pytest.mark.parametrize("rho, style", [(0.9, 0.3), (0.0, 0.0), (1.0, 0.5)])
def test_a_stressed_start_moves_every_steps_level_by_delta(rho, style):
    n, k, delta = 20_000, 12, -1.2
    p = Proposal.stressed(1, 2, 3, delta, rho, style, np.array([True, False]))
    shift = InnovationShift(
        u0=p.u0[0, :1].repeat(n),
        eta=p.eta[0, :1].repeat(n),
        eps=p.eps[0, :1].repeat(n, axis=0),
        steps=k,
        active=np.ones(n, bool),
    )
    z = _path(LevelProcess(np.full(n, 0.5), rho, style, seed=4, shift=shift), n, k)
    np.testing.assert_allclose(z.mean(axis=0), delta, atol=0.04)  # sd 1/sqrt(n) = 0.007
    np.testing.assert_allclose(z.std(axis=0), 1.0, atol=0.04)
    assert (p.u0[:, 1] == 0).all() and (p.eps[:, 1] == 0).all()  # the vehicle under test


def _toy(cs: np.ndarray, k: int, soft: float = 0.0):
    """A risk study on the innovations alone: scenario s's event is Σ_t z_t ≥ c_s over k
    steps at ρ = 0 (p_s = 1 - Φ(c_s / √k)), its severity c_s - Σ z_t - ``soft`` (a soft
    severity lies below the hard one and passes the event's level 0 before the event)."""

    def run(proposal: Proposal, scenario: np.ndarray, seed: int) -> Batch:
        n = len(scenario)
        rng = np.random.default_rng(seed)
        process = LevelProcess(
            np.full(n, 0.5),
            0.0,
            0.0,
            int(rng.integers(2**32)),
            shift=proposal.shift(scenario, k, rng),
        )
        sev = cs[scenario] - _path(process, n, k).sum(axis=1)
        return Batch(
            scenario=scenario,
            log_w=log_weights(process.log_ratio, 1, proposal.defensive),
            severity=sev - soft,
            event=sev <= 0,
            log_density=process.log_density,
            x_u0=process.x_u0[:, None],
            x_eta=process.x_eta[:, None],
            eps_sum=process.eps_sum[:, None],
            eps_count=process.eps_count[:, None],
            levels=np.empty(0),
            rollouts=None,
            event_level=0.0,
        )

    return run


def _tuned(cs, k, seed, pooled=False):
    run = _toy(cs, k)
    scenario = np.repeat(np.arange(len(cs)), 300)
    tuned = cross_entropy(
        lambda p, i: run(p, scenario, seed * 100 + i),
        len(cs),
        1,
        2,
        stages=8,
        elite=0.1,
        smoothing=0.7,
        max_shift=4.0,
        relevant={"u0": True, "eta": False, "eps": True},
        learned=np.array([True]),
        pooled=pooled,
    )
    return run, tuned


@pytest.mark.parametrize("pooled", [False, True])
def test_cross_entropy_raises_the_event_rate_and_the_estimate_is_unbiased(pooled):
    cs, k, n = np.array([9.0, 11.0]), 10, 3000  # p = 2.2e-3, 2.7e-4
    truth = 1 - norm_cdf(cs / np.sqrt(k))
    covered = 0
    for seed in range(5):
        run, tuned = _tuned(cs, k, seed, pooled)
        if pooled:  # one proposal for both scenarios
            np.testing.assert_array_equal(tuned.proposal.eps[0], tuned.proposal.eps[1])
        assert tuned.stages[0]["event_rate"] < 0.01  # naturalistic: a few events at most
        assert tuned.stages[-1]["scenarios_at_event"] == 2
        proposal = Proposal(tuned.proposal.u0, tuned.proposal.eta, tuned.proposal.eps, 0.1)
        final = run(proposal, np.repeat(np.arange(2), n), 10_000 + seed)
        assert final.event.mean() > 0.3  # the tuned proposal makes the event common
        samples = pd.DataFrame(
            {"scenario": final.scenario, "log_w": final.log_w, "event": final.event}
        )
        res = estimate(samples, np.full(2, tuned.rollouts / 2), 0.1, 200, 0)
        for row, p in zip(res["per_scenario"], truth, strict=True):
            assert abs(row["estimate"] - p) < 4 * np.sqrt(row["variance"])
        lo, hi = res["pooled"]["ci"]
        covered += lo <= truth.mean() <= hi
        assert res["pooled"]["acceleration"] > 10
    assert covered >= 4  # 95 % CIs: 5 of 5 expected, 4 allowed


def test_tuning_goes_on_until_the_events_are_an_elite_share():
    """With a soft severity 6 below the hard one, the naturalistic stage's elite quantile
    already passes the event's level (0) with a handful of events (p = 2.2e-3 of 300):
    tuning on them alone would stop there; it must go on until 10 % have the event."""
    run = _toy(np.array([9.0]), 10, soft=6.0)
    scenario = np.zeros(300, np.int64)
    tuned = cross_entropy(
        lambda p, i: run(p, scenario, 70 + i),
        1,
        1,
        2,
        stages=8,
        elite=0.1,
        smoothing=0.7,
        max_shift=4.0,
        relevant={"u0": True, "eta": False, "eps": True},
        learned=np.array([True]),
    )
    assert tuned.stages[0]["event_rate"] < 0.05 and len(tuned.stages) > 1
    assert tuned.stages[-1]["event_rate"] >= 0.1 and tuned.stages[-1]["scenarios_at_event"] == 1


def test_a_pooled_update_is_the_weighted_mean_over_every_scenarios_elite():
    """One scenario's elite alone would move its shift to its own draws' mean; pooled, both
    scenarios move to the likelihood-ratio-weighted mean of all elite draws."""
    x = np.array([1.0, 2.0, 3.0, 5.0, 7.0, 11.0])
    batch = Batch(
        scenario=np.array([0, 0, 0, 1, 1, 1]),
        log_w=np.log([1, 2, 1, 4, 1, 1.0]),
        severity=np.zeros(6),
        event=np.zeros(6, bool),
        log_density=np.zeros(6),
        x_u0=x[:, None],
        x_eta=np.zeros((6, 1)),
        eps_sum=2 * x[:, None, None],
        eps_count=np.full((6, 1, 1), 2.0),
        levels=np.empty(0),
        rollouts=None,
        event_level=0.0,
    )
    elite = np.array([True, True, False, True, False, False])
    old = Proposal.naturalistic(2, 1, 1)
    new = ce_update(
        old,
        batch,
        elite,
        {"u0": True, "eta": False, "eps": True},
        np.array([True]),
        smoothing=0.5,
        max_shift=10.0,
        pooled=True,
    )
    mean = (1 * 1 + 2 * 2 + 4 * 5) / (1 + 2 + 4)  # LR-weighted over the three elite
    np.testing.assert_allclose(new.u0, 0.5 * mean)
    np.testing.assert_allclose(new.eps, 0.5 * mean)  # eps_sum / eps_count is x per draw
    apart = ce_update(
        old,
        batch,
        elite,
        {"u0": True, "eta": False, "eps": True},
        np.array([True]),
        smoothing=0.5,
        max_shift=10.0,
    )
    np.testing.assert_allclose(apart.u0[:, 0], 0.5 * np.array([5 / 3, 5.0]))


def test_estimate_against_independent_formulas():
    samples = pd.DataFrame(
        {
            "scenario": [0, 0, 0, 0, 1, 1, 1, 1],
            "log_w": np.log([0.1, 0.2, 0.3, 0.4, 1.0, 1.0, 2.0, 4.0]),
            "event": [True, False, True, True, False, False, True, True],
        }
    )
    res = estimate(samples, np.array([4.0, 4.0]), 0.0, 0, 0)
    y0, y1 = np.array([0.1, 0, 0.3, 0.4]), np.array([0, 0, 2.0, 4.0])
    p = (y0.mean() + y1.mean()) / 2
    sd = np.sqrt(y0.var(ddof=1) / 4 + y1.var(ddof=1) / 4) / 2
    pooled = res["pooled"]
    assert pooled["estimate"] == pytest.approx(p)
    assert pooled["ci"] == pytest.approx([max(0, p - Z95 * sd), p + Z95 * sd])
    y = np.r_[y0, y1]
    assert pooled["ess"] == pytest.approx(y.sum() ** 2 / (y**2).sum())
    assert pooled["max_weight_share"] == pytest.approx(4.0 / y.sum())
    # plain MC needs p (1 - p) / sd^2 rollouts for this precision; we used 16
    assert pooled["acceleration"] == pytest.approx(p * (1 - p) / sd**2 / 16)
    assert pooled["log10_estimate"] == pytest.approx(np.log10(p))
    # weights of e^-2000 underflow; the log estimate does not: scenario 0 has 3 of 4 at e^-2000
    tiny = estimate(
        samples.assign(log_w=np.r_[np.full(4, -2000.0), -2000.0, -2001, 0, 0]),
        np.zeros(2),
        0.0,
        0,
        0,
    )
    scenario0 = (-2000 + np.log(3 / 4)) / np.log(10)
    assert tiny["per_scenario"][0]["estimate"] == 0.0
    assert tiny["per_scenario"][0]["log10_estimate"] == pytest.approx(scenario0, rel=1e-12)
    # ... and neither do the scale-free keys: those of scenario 0's weights times e^2000
    big = estimate(samples.assign(log_w=np.r_[np.zeros(4), 0.0, -1, 0, 0]), np.zeros(2), 0.0, 0, 0)
    for key in ("rel_half_width", "ess", "max_weight_share", "event_rollouts"):
        assert tiny["per_scenario"][0][key] == pytest.approx(big["per_scenario"][0][key]), key


def test_persistence_defaults_come_from_the_data_and_explicit_values_win(monkeypatch):
    from omegaconf import OmegaConf

    from tailq.risk.task import persistence

    est = types.SimpleNamespace(
        rho=0.42, rho_ci=(0.4, 0.44), style=0.2, style_ci=(0.1, 0.3), n_vehicles=10, frame_rate=25.0
    )
    module = types.ModuleType("tailq.rollout.persistence")
    module.estimate_persistence = lambda run: est
    monkeypatch.setitem(sys.modules, "tailq.rollout.persistence", module)
    got = persistence(OmegaConf.create({"rho": None, "style": None}), "run")
    assert (got["rho"], got["style"], got["rho_ci"]) == (0.42, 0.2, [0.4, 0.44])
    got = persistence(OmegaConf.create({"rho": 0.9, "style": None}), "run")
    assert (got["rho"], got["style"]) == (0.9, 0.2)
    assert persistence(OmegaConf.create({"rho": 0.0, "style": 0.0}), "run")["source"] == "config"


# The task and the CLI -------------------------------------------------------------------------

TINY_STUDY = [
    "rollout.ego=tailq.rollout.ego:ACC",
    "rollout.rho=0.9",
    "rollout.style=0",
    "rollout.scenarios=2",
    "rollout.duration=1",
    "rollout.ego_position=leader",
    "risk.event=gap_below",
    "risk.threshold=30",
    "risk.ce_rollouts=20",
    "risk.stages=2",
    "risk.design_candidates=3",
    "risk.design_rounds=1",
    "risk.design_bisections=2",
    "risk.design_refine=1",
    "risk.rollouts=24",
    "risk.batch=16",
    "risk.failures=2",
    "risk.bootstrap=50",
    "progress=false",
]


def test_four_shards_merged_equal_one_run(trained, tmp_path):
    from tailq.risk.task import run

    base = [f"run={trained}", f"paths.root={tmp_path}", *TINY_STUDY, "risk.shards=4"]
    one = run(compose("risk", base))
    parts = [run(compose("risk", [*base, f"risk.shard={i}"])) for i in range(4)]
    merged = run(
        compose("risk", [f"paths.root={tmp_path}", f"merge=[{','.join(map(str, parts))}]"])
    )
    a, b = (json.loads((p / "metrics.json").read_text()) for p in (one, merged))
    for key in (
        "estimate",
        "ci",
        "ci_scenario_bootstrap",
        "rel_half_width",
        "ess",
        "acceleration",
        "rollouts",
        "per_scenario",
        "failure_levels_beyond_trained",
        "failures",
    ):
        assert a[key] == b[key], key
    pd.testing.assert_frame_equal(
        pd.read_parquet(one / "samples.parquet"), pd.read_parquet(merged / "samples.parquet")
    )
    assert a["event_rollouts"] > 0 and len(a["failures"]) == 2
    none = run(compose("risk", [*base, "risk.failures=0"]))
    assert json.loads((none / "metrics.json").read_text())["failures"] == []
    assert pd.read_parquet(none / "failures.parquet").empty
    with pytest.raises(TailqError, match="shard 0 appears twice"):
        run(compose("risk", [f"paths.root={tmp_path}", f"merge=[{parts[0]},{parts[0]}]"]))


def test_cli_sweep_of_shards_and_merge(trained, tmp_path):
    args = [
        f"run={trained}",
        f"paths.root={tmp_path}",
        *TINY_STUDY,
        "risk.shards=2",
        "risk.design_points=2",
    ]
    sweep = last_output(run_cli("risk", "-m", *args, "risk.shard=0,1", cwd=ROOT))
    merged = last_output(run_cli("risk", f"paths.root={tmp_path}", f"merge=[{sweep}]", cwd=ROOT))
    m = json.loads((merged / "metrics.json").read_text())
    tuning = m["tuning"]["rollouts"]  # the design search's, counted once
    assert m["tuning"]["method"] == "design" and tuning >= 2 * 2 * 3
    assert np.shape(m["tuning"]["design_cost"]) == (2, 2)  # 2 design points per scenario
    cover = m["tuning"]["cover"]  # the learned driver (position 1) at each of the 5 windows
    assert cover["searches"][0] == "position 1: u0, eps windows 0-1"
    assert cover["searches"][1:] == [f"position 1: eps windows {j}-{j + 1}" for j in (1, 2, 3)] + [
        "position 1: eps window 4"
    ]
    assert np.shape(cover["cost"]) == (2, 5) and np.shape(cover["kept"]) == (2, 2 + 5)
    proposal = json.loads((merged / "proposal.json").read_text())
    assert proposal["components"] == (2 + 5) * 3  # every point at the 3 default scales
    assert np.shape(proposal["u0"]) == (2 * 7 * 3, 2)
    assert m["shards_run"] == [0, 1] and m["rollouts"] == 2 * 24 + tuning
    assert 0 <= m["ci"][0] <= m["estimate"] <= m["ci"][1]
    fail = pd.read_parquet(merged / "failures.parquet")
    learned = fail[fail["vehicle"] > 1]
    acted = learned["a"].notna()  # a level each step the driver acted, none after
    assert learned.loc[acted, "level"].between(0, 1).all()
    assert learned.loc[~acted, "level"].isna().all()
    assert fail.loc[fail["vehicle"] == 1, "level"].isna().all()  # the vehicle under test
    assert (merged / "figures" / "convergence.png").is_file()


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["risk.event=crash"], "risk.event"),
        (["rollout.ego=null"], "rollout.ego: tailq risk estimates how often a vehicle under test"),
        (["risk.event=ttc_below", "risk.threshold=null"], "must be set for risk.event=ttc_below"),
        (["run=null"], "run: tailq risk needs the training run"),
    ],
)
def test_bad_inputs_are_one_line_exit_2(overrides, message, tmp_path):
    proc = run_cli(
        "risk",
        "run=nowhere",
        f"paths.root={tmp_path}",
        *TINY_STUDY,
        *overrides,
        cwd=ROOT,
        check=False,
    )
    assert proc.returncode == 2, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and message in proc.stderr


@pytest.mark.parametrize(
    "method, message",
    [
        (
            "ce",
            "no rollout of the 2 cross-entropy stages.*raise risk.stages or risk.ce_rollouts,"
            r" start stressed \(risk.start=-1",
        ),
        (
            "design",
            # 6 mean paths of the design search, 120 of the 2 drivers × 5 windows covering ones
            r"no mean-path rollout of the design search \(126 rollouts\).* shifts up to"
            " risk.max_shift=0.1.*raise risk.max_shift",
        ),
    ],
)
def test_an_event_never_seen_in_tuning_says_what_to_change(method, message, trained, tmp_path):
    from tailq.risk.task import run

    cfg = compose(
        "risk",
        [
            f"run={trained}",
            f"paths.root={tmp_path}",
            *TINY_STUDY,
            "risk.event=collision",
            f"risk.method={method}",
            "risk.max_shift=0.1",
        ],
    )
    with pytest.raises(TailqError, match=message):
        run(cfg)
    assert not (tmp_path / "risk").exists()


def test_severities_against_the_trajectories(edge_pair):
    """Severities from the recorded positions and speeds: the vehicle under test (position
    0) accelerating into the head collides; braking behind it, it does not."""
    from tailq.risk.events import GAP_SCALE, TTC_INV_SCALE, severity
    from tailq.rollout.batched import simulate_batched
    from tailq.rollout.policies import ConstantPolicy

    def soft(x, tau):  # -tau log sum exp(-x / tau), written out
        return -tau * np.log(np.sum(np.exp(-np.asarray(x) / tau)))

    sc = edge_pair
    ro = simulate_batched(sc, [ConstantPolicy(15.0), ConstantPolicy(-1.0)], np.array([0]))
    coll_sev, crashed, _ = severity(ro, sc, 2, 0, "collision", None)
    _, hit, _ = severity(ro, sc, 2, 0, "gap_below", 3.0)
    ttc_sev, ttc_hit, _ = severity(ro, sc, 2, 0, "ttc_below", 1.5)
    t = ro.to_frame()
    ego, behind = t[t["vehicle"] == 1], t[t["vehicle"] == 2]
    gap_front = sc.leader_front[0, ego["step"]] - sc.leader_length[0] - ego["s_follower"]
    gap_back = (
        ego["s_follower"].to_numpy()[: len(behind)]
        - sc.follower_length[0]
        - behind["s_follower"].to_numpy()
    )
    assert crashed.all() and hit.all() and ttc_hit.all()
    expected = min(soft(gap_front, GAP_SCALE), soft(gap_back, GAP_SCALE))
    assert coll_sev[0] == pytest.approx(expected, abs=1e-9)
    assert coll_sev[0] <= min(gap_front.min(), gap_back.min()) <= 0
    assert ttc_sev[0] == -1e9
    # braking behind a head it does not reach: 1/TTC from the speeds and the gap
    ro = simulate_batched(sc, [ConstantPolicy(-0.5), ConstantPolicy(-0.5)], np.array([0]))
    ttc_sev, ttc_hit, level = severity(ro, sc, 2, 0, "ttc_below", 1.5)
    t = ro.to_frame()
    ego = t[t["vehicle"] == 1].set_index("step")
    gap = sc.leader_front[0, ego.index] - sc.leader_length[0] - ego["s_follower"]
    inv = [(ego["v"] - sc.leader_v[0, ego.index]) / gap]
    behind = t[t["vehicle"] == 2].set_index("step")
    gap = ego["s_follower"] - sc.follower_length[0] - behind["s_follower"]
    inv.append((behind["v"] - ego["v"]) / gap)
    assert ttc_sev[0] == pytest.approx(min(soft(-x, TTC_INV_SCALE) for x in inv), rel=1e-9)
    assert not ttc_hit[0] and max(x.max() for x in inv) < 1 / 1.5 and level == -1 / 1.5


def test_a_degenerate_weighted_sample_is_warned_about(capsys):
    from omegaconf import OmegaConf

    from tailq.risk.task import _report

    samples = pd.DataFrame(
        {
            "scenario": np.zeros(100, int),
            "log_w": np.r_[0.0, np.full(99, -9.0)],
            "event": np.ones(100, bool),
        }
    )
    res = estimate(samples, np.zeros(1), 0.1, 0, 0)
    beyond = {"weighted_beyond": 0.0, "weighted_steps": 0.0, "beyond": 0, "steps": 0}
    out = _report(res, beyond, (0.001, 0.999), OmegaConf.create({"ess_warning": 30.0}))
    assert res["pooled"]["ess"] < 1.1 and len(out["warnings"]) == 1
    assert "below risk.ess_warning=30" in capsys.readouterr().err
    fine = estimate(samples.assign(log_w=0.0), np.zeros(1), 0.1, 0, 0)
    assert (
        _report(fine, beyond, (0.001, 0.999), OmegaConf.create({"ess_warning": 30.0}))["warnings"]
        == []
    )
