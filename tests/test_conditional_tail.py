"""Conditional GPD tails (EQRN): recovery of a known xi(s), sigma(s), joins, folds, the CLI."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import fixed_level_rollout, last_output, run_main, run_with_variants
from test_evaluate import make_prepared

from tailq.models.conditional_tail import (
    ConditionalGPDTail,
    fit_conditional_tails,
    stop_rows,
    wrap,
)
from tailq.models.tail_choice import far_calibration, prefer_state
from tailq.models.tail_net import PATIENCE, TailNet, train_net
from tailq.models.tails import PRIOR_RANGE, XI_RANGE, fit_gpd

EDGE = 0.05  # the law's tails are exactly GPD beyond its 0.05 / 0.95 quantiles


def _truth(s: torch.Tensor) -> dict:
    """The simulated law's GPD (xi, sigma) beyond each edge: state-dependent in s1 and s2."""
    s = s.double()
    return {
        "upper": (-0.1 + 0.6 * s[:, 1], 0.3 + 0.6 * s[:, 2]),
        "lower": (0.4 - 0.4 * s[:, 2], 0.8 - 0.4 * s[:, 1]),
    }


def _gpd_excess(p: torch.Tensor, xi: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    return sigma * torch.expm1(-xi * torch.log(p)) / xi  # xi never 0 in these laws' test rows


class Known(torch.nn.Module):
    """The simulated law's exact quantile function: logistic between the edges, GPD(xi(s),
    sigma(s)) beyond them (so the threshold exceedance rates are exactly 0.05). Its cdf is
    the logistic body's everywhere (beyond the edges a lighter tail than the law's: a base
    whose own tail is wrong), or with ``exact`` the law's."""

    kind, fixed_levels, n_actions = "known", None, 1

    def __init__(self, edge: float = EDGE, truth=None, exact: bool = False) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))
        self.edge, self.truth, self.exact = edge, truth or _truth, exact

    def quantiles(self, s, alphas, a_cond=None):
        a = torch.as_tensor(alphas, dtype=torch.float64)[None].expand(len(s), -1)  # (N, L)
        return self._q(s, a)[:, :, None].to(s.dtype)

    def quantiles_at(self, s, u, a_cond=None):
        return self._q(s, u.double()).to(s.dtype)  # (N, 1)

    def cdf(self, s, a):
        dtype, s, a = s.dtype, s.double(), a.double()
        mu, b = (2 * s[:, 0] - 1)[:, None], (0.3 + 0.2 * s[:, 3])[:, None]
        body = torch.sigmoid((a - mu) / b)
        if not self.exact:
            return body.to(dtype)
        e, t = self.edge, self.truth(s)
        lo = mu + b * math.log(e / (1 - e))
        hi = mu - b * math.log(e / (1 - e))
        (xi_u, sig_u), (xi_l, sig_l) = t["upper"], t["lower"]

        def survival(z, xi, sigma):  # the GPD's share beyond an excess z > 0
            t = (1 + xi[:, None] * z.clamp_min(0) / sigma[:, None]).clamp_min(0)
            return t ** (-1 / xi[:, None])

        up = 1 - e * survival(a - hi, xi_u, sig_u)
        down = e * survival(lo - a, xi_l, sig_l)
        return torch.where(a > hi, up, torch.where(a < lo, down, body)).to(dtype)

    def _q(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        s = s.double()
        mu, b = (2 * s[:, 0] - 1)[:, None], (0.3 + 0.2 * s[:, 3])[:, None]
        e = self.edge
        body = mu + b * torch.logit(a.clamp(e, 1 - e))
        t = self.truth(s)
        lo = mu + b * torch.logit(torch.tensor(e, dtype=torch.float64))
        hi = mu - b * torch.logit(torch.tensor(e, dtype=torch.float64))
        up = hi + _gpd_excess(
            ((1 - a) / e).clamp(max=1), t["upper"][0][:, None], t["upper"][1][:, None]
        )
        down = lo - _gpd_excess(
            (a / e).clamp(max=1), t["lower"][0][:, None], t["lower"][1][:, None]
        )
        return torch.where(a > 1 - e, up, torch.where(a < e, down, body))


def _rows(n: int, seed: int, law: Known | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    s = torch.rand(n, 5, generator=g, dtype=torch.float64)
    u = torch.rand(n, 1, generator=g, dtype=torch.float64).clamp(1e-12, 1 - 1e-12)
    return s.float(), (law or Known())._q(s, u).float()


@pytest.fixture(scope="module")
def fitted():
    s, a = _rows(200_000, 0)
    base = Known()
    groups = np.arange(len(s)) // 20  # 10,000 "vehicles" of 20 rows
    # the upper shape reaches 0.5, the edge of the shape prior's support: recovery is the
    # plain likelihood's (tail.prior=none)
    params = fit_conditional_tails(
        base, s, a, groups, "state", "state", 0.05, 0.25, 0.95, 30, prior=False
    )
    return base, params


def test_the_conditional_gpd_recovers_a_known_state_dependent_shape_and_scale(fitted):
    base, params = fitted
    tailed = wrap(base, params)
    assert isinstance(tailed, ConditionalGPDTail)
    test, _ = _rows(4000, 1)
    got = tailed.tail_params(test)
    truth = _truth(test)
    for side in ("lower", "upper"):
        threshold, sigma, xi, rate = got[(0, side)]
        xi_true, sigma_true = truth[side]
        # ~6,700 exceedances a side in the fit part: a local MLE over a tenth of the states
        # has a shape standard error of (1 + xi) / sqrt(670) ~ 0.05, so 0.06 on average is
        # the fit's noise; one constant shape would be 0.15 off on average
        assert float((xi.double() - xi_true).abs().mean()) < 0.06, side
        assert float((xi.double() - xi_true.mean()).abs().mean()) > 0.1  # what constant misses
        assert float(np.corrcoef(xi.double().numpy(), xi_true.numpy())[0, 1]) > 0.9
        assert float(((sigma.double() - sigma_true) / sigma_true).abs().mean()) < 0.1, side
        assert rate == pytest.approx(EDGE, rel=0.05)  # the exact law: 5 % beyond each edge
        # the base's own (logistic) tail is lighter than the law's: the GPD is kept, by far
        assert params["tails"][side] == "gpd"
        own = params["choice"][side]["own_tail"]
        assert own["tail"] == "gpd" and own["gpd_gain"] > 3 * own["gpd_gain_se"] > 0
        assert torch.allclose(
            threshold, base.quantiles(test, [EDGE if side == "lower" else 1 - EDGE])[:, 0, 0]
        )


def test_the_conditional_tail_is_monotone_and_continuous_over_a_grid_of_states(fitted):
    base, params = fitted
    tailed = wrap(base, params)
    # a grid over the states, corners and beyond the fit's range included
    axes = [torch.tensor([-0.5, 0.0, 0.5, 1.0, 1.5])] * 3
    grid = torch.cartesian_prod(*axes)  # (125, 3)
    s = torch.cat([grid, torch.full((len(grid), 2), 0.5)], dim=1).float()
    s = s[:, [0, 1, 2, 3, 4]]
    levels = np.concatenate(
        [
            np.geomspace(1e-7, EDGE * (1 - 1e-6), 80),
            [0.3, 0.5, 0.7],
            1 - np.geomspace(EDGE * (1 - 1e-6), 1e-7, 80),
        ]
    )
    q = tailed.quantiles(s, levels.tolist())[:, :, 0].double()
    assert bool((q.diff(dim=1) >= 0).all())
    assert bool((q[:, :60].diff(dim=1) > 0).all())  # strictly, where the GPD has a scale
    for edge, step in ((EDGE, -1e-9), (1 - EDGE, 1e-9)):
        near = tailed.quantiles(s, [edge + step])
        assert torch.allclose(near, base.quantiles(s, [edge]), atol=1e-4)
    # per-row levels and the cdf agree with the quantiles: exact inverses
    u = torch.tensor(levels[[0, 20, 150, 160]], dtype=torch.float32)
    for alpha in u:
        at = tailed.quantiles_at(s, torch.full((len(s), 1), float(alpha)))
        assert torch.allclose(at, tailed.quantiles(s, [float(alpha)])[:, 0], rtol=1e-5)
        back = tailed.cdf(s, at).double()
        assert torch.allclose(back, torch.full_like(back, float(alpha)), rtol=1e-3, atol=1e-9)


def test_the_threshold_choice_avoids_a_level_where_the_law_is_not_yet_its_tail():
    # GPD(0.4, 0.5) only beyond the 0.01 / 0.99 quantiles; between 0.05 and 0.01 the logistic
    # body, whose exponential tail a GPD fitted from 0.05 takes for the far one
    law = Known(
        0.01,
        lambda s: {
            side: (
                torch.full((len(s),), 0.4, dtype=torch.float64),
                torch.full((len(s),), 0.5, dtype=torch.float64),
            )
            for side in ("lower", "upper")
        },
    )
    s, a = _rows(150_000, 3, law)
    params = fit_conditional_tails(
        law, s, a, np.arange(len(s)) // 20, "state", "state", None, None, None, 30
    )
    for side in ("lower", "upper"):
        choice = params["choice"][side]
        by_level = {c["level"]: c["deviance"] for c in choice["candidates"]}
        inner = 0.05 if side == "lower" else 0.95
        assert set(by_level) == (
            {0.001, 0.01, 0.05} if side == "lower" else {0.999, 0.99, 0.95}
        )  # 100 beyond 0.001 in the fit part
        assert choice["chosen"] != inner and by_level[inner] > by_level[choice["chosen"]]
        assert params[side] == choice["chosen"]


def test_early_stop_rows_are_whole_vehicles_apart_from_the_fit_rows():
    groups = np.repeat(np.arange(300), 7)
    stop = stop_rows(groups, len(groups), seed=0).numpy()
    assert not set(groups[stop]) & set(groups[~stop])
    assert 0.3 < stop.mean() < 0.37  # a third of the vehicles
    assert np.array_equal(stop, stop_rows(groups, len(groups), seed=0).numpy())  # seeded


def test_the_tail_fit_scores_only_rows_the_model_never_trained_on(tmp_path, monkeypatch):
    """Out of fold: every row whose threshold quantile defines an exceedance is a
    validation row, none a training row."""
    from conftest import compose

    import tailq.models.conditional_tail as ct
    from tailq import train

    data = make_prepared(tmp_path, "1d", vehicles=300, rows=20)  # one frame in every split
    splits, scored = {}, []
    real_tensors, real_quantiles = train._tensors, ct.held_out_quantiles

    def tensors(prepared, split):  # the splits told apart: each its own offset in dhw (m)
        s, a = real_tensors(prepared, split)
        splits[split] = s + torch.tensor([{"train": 0.0, "val": 0.25}[split], 0, 0, 0, 0])
        return splits[split], a

    def spy(model, s, a, levels, batch=65_536):
        scored.append(s.detach().cpu().clone())
        return real_quantiles(model, s, a, levels, batch)

    monkeypatch.setattr(train, "_tensors", tensors)
    monkeypatch.setattr(ct, "held_out_quantiles", spy)
    train.run(
        compose(
            "train",
            [
                f"dataset={data}",
                "model=dgp",
                "tail=gpd",
                "tail.shape=state",
                "tail.scale=state",
                "tail.min_exceedances=10",
                "trainer.epochs=2",
                "progress=false",
                f"paths.root={tmp_path}",
            ],
        )
    )
    rows = {k: {tuple(r) for r in v.tolist()} for k, v in splits.items()}
    seen = {tuple(r) for part in scored for r in part.tolist()}
    assert scored and seen <= rows["val"] and not seen & rows["train"]


@pytest.mark.parametrize("feature_set", ["1d", "2d"])
def test_conditional_tail_from_the_cli_records_its_threshold_choice(feature_set, tmp_path):
    data = make_prepared(tmp_path, feature_set, vehicles=300, rows=20)
    run = last_output(
        run_main(
            "train",
            f"dataset={data}",
            "model=dgp",
            "tail=gpd",
            "tail.shape=state",
            "tail.scale=state",
            "tail.min_exceedances=10",
            "trainer.epochs=3",
            "progress=false",
            f"paths.root={tmp_path}",
            cwd=tmp_path,
        )
    )
    tail = json.loads((run / "summary.json").read_text())["tail"]
    assert (tail["shape"], tail["scale"]) == ("state", "state")
    assert tail["seconds"] > 0  # the tail fit's cost, beside train_seconds
    for side in ("lower", "upper"):
        cands = tail["choice"][side]["candidates"]
        chosen = next(c for c in cands if c["level"] == tail["choice"][side]["chosen"])
        used = [dim[side]["parametrisation"] for dim in tail["dims"]]
        assert used == [r["parametrisation"] for r in chosen["dims"]]  # what the record says
        assert set(used) <= {"state", "constant"}
        assert [c["level"] for c in cands]  # 6,000 val rows: 0.05 and 0.01 candidates at least
        best = min(cands, key=lambda c: c["deviance"])
        assert tail["choice"][side]["chosen"] == best["level"] == tail[side]
    from tailq.api import load

    gpd = load(run, variant="gpd")
    assert gpd.name == "DGP+GPD" and isinstance(gpd.model, ConditionalGPDTail)
    states = np.full((3, len(gpd.feature_names)), 10.0)
    q = gpd.quantiles(states, [1e-6, 0.5, 1 - 1e-6])
    assert np.isfinite(q).all() and (np.diff(q, axis=1) > 0).all()


@pytest.mark.parametrize(
    ("override", "line"),
    [
        ("tail.shape=curved", "tail.shape=curved: must be one of"),
        ("tail.scale=x", "tail.scale=x: must be one of"),
    ],
)
def test_bad_tail_options_are_one_line_exit_2(override, line, tmp_path: Path):
    proc = run_main(
        "train",
        "model=dgp",
        "tail=gpd",
        override,
        f"paths.root={tmp_path}",
        cwd=tmp_path,
        check=False,
    )
    assert proc.returncode == 2 and line in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_rollout_drives_with_a_conditional_tail(trained, tmp_path):
    import pandas as pd

    def fit(model, s, a, names):
        tail = fit_conditional_tails(model, s, a, None, "state", "state", 0.01, 0.05, 0.99, 5)
        return {"tail": tail}

    run = run_with_variants(trained, tmp_path, fit)
    args = [*fixed_level_rollout(run, tmp_path, 0.9999), "rollout.variant=gpd"]
    out = last_output(run_main("rollout", *args, cwd=tmp_path))
    assert json.loads((out / "metrics.json").read_text())["model"] == "QR+GPD"
    tail = pd.read_parquet(out / "trajectories.parquet")
    assert set(tail["policy"]) == {"QR+GPD", "log"}


def test_prefer_state_keeps_the_state_fit_only_beyond_one_standard_error():
    rng = np.random.default_rng(5)
    for shift in (0.0, 0.02, 0.05, 0.2):
        constant = rng.normal(1.0, 0.3, 400)
        state = constant - shift + rng.normal(0.0, 0.5, 400)
        gain = constant - state
        se = gain.std(ddof=1) / np.sqrt(len(gain))  # the sample standard error, by hand
        keep, mean, got_se = prefer_state(torch.tensor(state), torch.tensor(constant))
        assert mean == pytest.approx(gain.mean()) and got_se == pytest.approx(se)
        assert keep == (gain.mean() > se)
    # a mean gain of 0.02 whose standard error is 0.15: the constant fit
    assert not prefer_state(torch.zeros(3), torch.tensor([0.3, -0.2, -0.04]))[0]
    # a state fit whose deviance is infinite on a held-out row (outside its support) loses
    assert not prefer_state(torch.tensor([0.0, math.inf]), torch.tensor([1.0, 1.0]))[0]


def test_a_constant_tail_on_few_exceedances_falls_back_to_the_constant_fit():
    # xi and sigma / d(s) the same in every state (d(s) = q_0.95 - q_0.75 is 2.20 b(s)), so
    # a state net on ~200 exceedances a side can only fit noise: the tail is the constant MLE
    xi, ratio = 0.1, 0.5

    def constant_law(s):
        sigma = ratio * 2.1972 * (0.3 + 0.2 * s[:, 3])
        return {side: (torch.full_like(sigma, xi), sigma) for side in ("lower", "upper")}

    law = Known(EDGE, constant_law)
    s, a = _rows(6000, 3, law)
    groups = np.arange(len(s)) // 20
    params = fit_conditional_tails(
        law, s, a, groups, "state", "state", 0.05, 0.25, 0.95, 30, prior=False, own_tail=False
    )  # the fallback to the constant MLE is what is tested (the base's logistic tail is near
    # this law's on 100 rows)
    # the upper net did move (steps past the patience) on the fit part, and is set aside
    assert params["dims"][0]["upper"]["steps"] > PATIENCE
    tailed = wrap(law, params)
    test, _ = _rows(500, 5, law)
    fit = ~stop_rows(groups, len(s), 0)
    q = law.quantiles(s, [0.05, 0.25, 0.75, 0.95]).double()[:, :, 0]  # (N, 4)
    qt = law.quantiles(test, [0.05, 0.25, 0.75, 0.95]).double()[:, :, 0]
    for side, alpha in (("lower", 1e-6), ("upper", 1 - 1e-6)):
        assert params["dims"][0][side]["parametrisation"] == "constant", side
        if side == "lower":
            over, spread = q[:, 0] - a[:, 0], q[:, 1] - q[:, 0]
            thr, d = qt[:, 0], qt[:, 1] - qt[:, 0]
        else:
            over, spread = a[:, 0] - q[:, 3], q[:, 3] - q[:, 2]
            thr, d = qt[:, 3], qt[:, 3] - qt[:, 2]
        keep = fit & (over > 0)
        xi_hat, beta = fit_gpd((over[keep] / spread[keep]).numpy())  # the fit part's MLE
        rate = float((over > 0).double().mean())
        excess = beta * d * ((1e-6 / rate) ** -xi_hat - 1) / xi_hat  # POT quantile, by hand
        want = thr - excess if side == "lower" else thr + excess
        got = tailed.quantiles(test, [alpha])[:, 0, 0].double()
        assert torch.allclose(got, want, rtol=1e-4), side


def test_the_base_s_own_tail_is_kept_where_it_is_the_law():
    # a base whose cdf is the law's everywhere, the law GPD(0.4, 0.5) only beyond its 0.01 /
    # 0.99 quantiles: a GPD from the 0.05 / 0.95 thresholds takes the logistic body between
    # for its tail, the base's own tail is the law, so each side keeps it, and the tailed
    # model is the base at every level, through every one of its paths
    law = Known(
        0.01,
        lambda s: {
            side: (
                torch.full((len(s),), 0.4, dtype=torch.float64),
                torch.full((len(s),), 0.5, dtype=torch.float64),
            )
            for side in ("lower", "upper")
        },
        exact=True,
    )
    # (the decade check's 95 % interval misses the exact law's share in 1 draw of 20 a side:
    # seed 7 draws 260 rows beyond the lower 5e-4 quantile where 300 are due)
    s, a = _rows(60_000, 8, law)
    params = fit_conditional_tails(
        law, s, a, np.arange(len(s)) // 20, "state", "state", EDGE, 0.25, 1 - EDGE, 30
    )
    assert params["tails"] == {"lower": "base", "upper": "base"}
    for side in ("lower", "upper"):
        own = params["choice"][side]["own_tail"]
        assert own["tail"] == "base" and own["gpd_gain"] < -own["gpd_gain_se"] < 0
        assert own["far"]["dims"][0]["calibrated"]
    tailed = wrap(law, params)
    test, _ = _rows(300, 8, law)
    levels = [1e-6, 1e-4, 0.02, 0.5, 0.98, 1 - 1e-4, 1 - 1e-6]
    assert torch.allclose(tailed.quantiles(test, levels), law.quantiles(test, levels))
    u = torch.full((len(test), 1), 1e-5)
    at = tailed.quantiles_at(test, u)
    assert torch.allclose(at, law.quantiles_at(test, u))
    assert torch.allclose(tailed.cdf(test, at).double(), u.double(), rtol=1e-3)
    assert tailed.tail_params(test) == {}  # no GPD to check on either side
    assert all(tailed.predicts(x) for x in levels)
    # the record alone, not the fit, decides: the same parameters told "gpd" extrapolate
    gpd = wrap(law, {**params, "tails": {"lower": "gpd", "upper": "gpd"}})
    assert not torch.allclose(gpd.quantiles(test, [1e-6]), law.quantiles(test, [1e-6]))


def test_one_side_left_to_the_base_keeps_the_other_side_s_gpd_monotone_and_continuous(fitted):
    base, params = fitted
    tailed = wrap(base, {**params, "tails": {"lower": "base", "upper": "gpd"}})
    full = wrap(base, params)
    test, _ = _rows(500, 9)
    levels = np.concatenate([np.geomspace(1e-7, 0.04, 40), [0.5], 1 - np.geomspace(0.04, 1e-7, 40)])
    q = tailed.quantiles(test, levels.tolist())[:, :, 0].double()
    assert bool((q.diff(dim=1) >= 0).all())
    assert torch.allclose(q[:, :40], base.quantiles(test, levels[:40].tolist())[:, :, 0].double())
    assert torch.allclose(q[:, 41:], full.quantiles(test, levels[41:].tolist())[:, :, 0].double())
    assert set(tailed.tail_params(test)) == {(0, "upper")}
    draws = tailed.sample(test[:50], 2000, generator=torch.Generator().manual_seed(0))
    assert draws.shape == (50, 2000, 1) and bool(torch.isfinite(draws).all())


def test_the_shape_prior_brings_a_small_sample_s_shape_closer_to_the_truth():
    # 40 exceedances of an exponential tail (xi = 0) a fit, 300 fits: the MLE's shape is
    # skewed and spread (sd ~ 0.17); the generalized MLE under the geophysical prior is
    # nearer the truth in mean squared error (Martins & Stedinger 2001, table 2)
    rng = np.random.default_rng(0)
    mle, gml = [], []
    for _ in range(300):
        z = rng.exponential(1.0, 40)
        mle.append(fit_gpd(z)[0])
        gml.append(fit_gpd(z, prior=True)[0])
    mse_mle, mse_gml = np.mean(np.square(mle)), np.mean(np.square(gml))
    assert mse_gml < 0.6 * mse_mle
    assert max(gml) < 0.5 and max(mle) > 0.3  # the prior's support; the MLE's heavy draws


def test_the_decade_check_flags_a_base_whose_far_quantile_leaves_twice_its_share():
    a = torch.linspace(0, 1, 100_001, dtype=torch.float64)[:, None]  # uniform shares
    right, wrong = (torch.full((len(a), 1), x, dtype=torch.float64) for x in (1e-3, 2e-3))
    assert far_calibration(a, right, "lower", 1e-3)[0]["calibrated"]
    (bad,) = far_calibration(a, wrong, "lower", 1e-3)
    assert not bad["calibrated"] and bad["beyond"] == 200 and bad["ci"][0] > 1e-3
    (up,) = far_calibration(a, 1 - wrong, "upper", 1e-3)
    assert not up["calibrated"] and up["beyond"] == 200


@pytest.mark.parametrize("prior", [True, False])
def test_the_tail_nets_loss_has_the_shape_fit_of_fit_gpd(prior):
    # A constant net trained on 40 exceedances of a light tail (xi = -0.4) ends where fit_gpd
    # does: at the generalized MLE under the shape prior (pulled towards 0.1), or at the MLE.
    rng = np.random.default_rng(3)
    z = 0.5 * ((1 - rng.random(40)) ** 0.4 - 1) / -0.4
    s = torch.from_numpy(rng.normal(size=(40, 2)))
    part = (s, torch.zeros(40, dtype=torch.float64), torch.ones(40, dtype=torch.float64))
    part += (torch.from_numpy(z),)
    net = TailNet(3, "constant", "spread", xi_range=PRIOR_RANGE if prior else XI_RANGE).double()
    net.start_at(0.3, 1.0)
    train_net(net, part, part, prior)
    with torch.no_grad():
        xi = float(net(*part[:3])[1].mean())
    assert xi == pytest.approx(fit_gpd(z, prior)[0], abs=0.04)
    assert (xi > -0.2) == prior  # the prior's pull is the difference, not noise
