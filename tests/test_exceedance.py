"""Tests of the oracle-free evidence: Clopper-Pearson intervals, exceedance flags, GPD checks."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import torch
from conftest import last_output, run_main
from test_evaluate import GaussianModel, _prepared, make_prepared

from tailq.evaluation import tables
from tailq.evaluation.exceedance import (
    EXTREME_LEVELS,
    TailScore,
    anderson_darling_exponential,
    beta_cdf,
    clopper_pearson,
    exponential_scores,
    ks_exponential,
    qq_points,
)
from tailq.evaluation.options import BootstrapConfig
from tailq.evaluation.plan import Method, Settings
from tailq.evaluation.scoring import score_dataset
from tailq.evaluation.sums import VehicleBlocks
from tailq.models.tails import GPDTail


def _log_binom_pmf(i: np.ndarray, n: int, p: float) -> np.ndarray:
    lg = np.vectorize(math.lgamma, otypes=[float])
    return lg(n + 1) - lg(i + 1) - lg(n - i + 1) + i * math.log(p) + (n - i) * math.log1p(-p)


def _binom_sf(k: int, n: int, p: float) -> float:
    """P(X >= k), X ~ Bin(n, p), by summing the probabilities term by term."""
    return float(np.exp(_log_binom_pmf(np.arange(k, n + 1), n, p)).sum())


def _binom_cdf(k: int, n: int, p: float) -> float:
    return float(np.exp(_log_binom_pmf(np.arange(0, k + 1), n, p)).sum())


def test_clopper_pearson_matches_published_values_and_closed_forms():
    # R 4.3: binom.test(x, 10)$conf.int, 7 digits
    published = {
        0: (0.0, 0.3084971),
        1: (0.002528579, 0.4450161),
        5: (0.1870860, 0.8129140),
        10: (0.6915029, 1.0),
    }
    lo, hi = clopper_pearson(np.array(list(published)), 10)
    for (want_lo, want_hi), got_lo, got_hi in zip(published.values(), lo, hi, strict=True):
        assert got_lo == pytest.approx(want_lo, abs=1e-7)
        assert got_hi == pytest.approx(want_hi, abs=1e-7)
    for n in (1, 7, 1000, 10**6):  # k = 0 and k = n: (1 - ci)/2 = p^n in closed form
        lo, hi = clopper_pearson(np.array([0, n]), n)
        assert hi[0] == pytest.approx(1 - 0.025 ** (1 / n), rel=1e-12)
        assert lo[1] == pytest.approx(0.025 ** (1 / n), rel=1e-12)
        assert (lo[0], hi[1]) == (0.0, 1.0)


@pytest.mark.parametrize(
    ("k", "n"), [(1, 20), (7, 50), (3, 10**6), (40, 100_000), (50_000, 100_000), (99_990, 100_000)]
)
def test_clopper_pearson_bounds_leave_exactly_2_5_percent_in_each_binomial_tail(k, n):
    lo, hi = (float(x) for x in clopper_pearson(k, n))
    assert _binom_sf(k, n, lo) == pytest.approx(0.025, rel=1e-8)  # P(X >= k | lo)
    assert _binom_cdf(k, n, hi) == pytest.approx(0.025, rel=1e-8)  # P(X <= k | hi)


def test_incomplete_beta_matches_its_binomial_identity():
    # I_p(k, n - k + 1) = P(X >= k), X ~ Bin(n, p), on both sides of the fraction's switch
    for k, n, p in ((3, 10, 0.1), (3, 10, 0.6), (200, 500, 0.39), (200, 500, 0.41)):
        assert float(beta_cdf(p, k, n - k + 1)) == pytest.approx(_binom_sf(k, n, p), rel=1e-10)


def _by_hand(prepared, model, levels):
    """Rows below the model's quantile and vehicles with a row beyond it, per level (1d)."""
    frame = pq.read_table(prepared.split_path("test")).to_pandas()
    frame = frame[~frame["override"]]
    s = torch.as_tensor(frame[prepared.feature_names].to_numpy(np.float64, copy=True))
    q = model.quantiles(s, torch.tensor(levels, dtype=torch.float64))[:, :, 0].numpy()
    a = frame["a_lon"].to_numpy()[:, None]
    below = a < q  # (N, L)
    beyond = np.where(np.array(levels) >= 0.5, ~below, below)
    vehicles = pd.DataFrame(beyond).groupby(frame["vehicle_id"].to_numpy()).any().sum()
    return below.sum(0), vehicles.to_numpy()


def test_exceedances_count_the_rows_and_flag_a_miscalibrated_model_only(tmp_path):
    prepared = _prepared(make_prepared(tmp_path, vehicles=400, rows=50, seed=3, override_every=9))
    methods = [Method("exact", GaussianModel()), Method("narrow", GaussianModel(0.8))]
    entries, _, _ = score_dataset(
        prepared, methods, Settings(bootstrap=BootstrapConfig(n=20)), None
    )
    exact, narrow = (e["exceedance"] for e in entries)
    levels = sorted([*Settings().levels, *EXTREME_LEVELS])
    assert exact["levels"] == levels and exact["rows"] == entries[0]["rows"]
    below, vehicles = _by_hand(prepared, GaussianModel(), levels)
    items = [exact["per_dim"]["a_lon"][f"{x:g}"] for x in levels]
    assert [it["below"] for it in items] == below.tolist()
    assert [it["vehicles_beyond"] for it in items] == vehicles.tolist()
    for it, x in zip(items, levels, strict=True):
        assert it["rate"] == it["below"] / exact["rows"]
        assert it["ci"] == pytest.approx(
            [float(b) for b in clopper_pearson(it["below"], exact["rows"])]
        )
        assert it["beyond"] == (exact["rows"] - it["below"] if x >= 0.5 else it["below"])
    # calibrated: no flag; too narrow: too many rows beyond every outer quantile, not the median
    assert exact["flagged"] == []
    flagged = set(narrow["flagged"])
    assert {
        "a_lon@0.001",
        "a_lon@0.01",
        "a_lon@0.05",
        "a_lon@0.95",
        "a_lon@0.99",
        "a_lon@0.999",
    } <= flagged and "a_lon@0.5" not in flagged
    assert narrow["per_dim"]["a_lon"]["0.01"]["beyond"] > 1.5 * 0.01 * narrow["rows"]


def test_the_oracle_is_checked_as_the_methods_are(tmp_path):
    from test_evaluate import GaussianOracle

    prepared = _prepared(make_prepared(tmp_path, vehicles=50, rows=20, seed=1))
    methods = [Method("exact", GaussianModel())]
    (entry,), oracle, _ = score_dataset(
        prepared, methods, Settings(bootstrap=BootstrapConfig(n=0)), GaussianOracle()
    )
    # the same law, the same rows: the same counts at the configured levels
    assert oracle["exceedance"]["levels"] == Settings().levels
    for key, item in oracle["exceedance"]["per_dim"]["a_lon"].items():
        assert item["below"] == entry["exceedance"]["per_dim"]["a_lon"][key]["below"], key
    md = tables.to_markdown(
        tables.exceedance_tables({"methods": [entry], "oracle": [oracle]}, "1d")[0]
    )
    assert "| *oracle* |" in md and "| *expected* | *0.01* | *0.1* | *1* | *10* |" in md


def test_a_model_with_fixed_levels_is_checked_at_those_only(tmp_path):
    from test_evaluate import FixedLevels

    prepared = _prepared(make_prepared(tmp_path, vehicles=10, rows=10))
    (entry,), _, _ = score_dataset(
        prepared,
        [Method("QR", FixedLevels([0.01, 0.5, 0.99]))],
        Settings(bootstrap=BootstrapConfig(n=0)),
        None,
    )
    assert entry["exceedance"]["levels"] == [0.01, 0.5, 0.99]


def _gpd_draws(rng: np.random.Generator, n: int, xi: float, beta: float) -> np.ndarray:
    u = 1 - rng.random(n)
    return beta * (u**-xi - 1) / xi if xi else beta * -np.log(u)


def test_gpd_exceedances_scored_by_their_own_law_are_exponential_and_by_another_not():
    rng = np.random.default_rng(0)
    z = _gpd_draws(rng, 2000, 0.3, 0.5)
    sigma = np.full_like(z, 0.5)
    e = exponential_scores(z, sigma, np.full_like(z, 0.3))
    d, p = ks_exponential(e)
    assert d < 0.04 and p > 0.01 and anderson_darling_exponential(e) < 2.492
    wrong = exponential_scores(z, sigma, np.zeros_like(z))  # a light tail for a heavy one
    d, p = ks_exponential(wrong)
    assert d > 0.08 and p < 1e-6 and anderson_darling_exponential(wrong) > 10


def test_ks_p_values_are_uniform_under_the_null():
    rng = np.random.default_rng(1)
    p = np.array([ks_exponential(rng.exponential(size=100))[1] for _ in range(400)])
    assert 0.02 < (p < 0.05).mean() < 0.09 and 0.4 < (p < 0.5).mean() < 0.6


def test_the_qq_envelope_holds_95_percent_of_each_order_statistic():
    n = 40
    qq = qq_points(np.arange(1.0, n + 1), points=n)
    lo, hi = np.array(qq["lo"]), np.array(qq["hi"])
    sims = np.sort(np.random.default_rng(2).exponential(size=(4000, n)), axis=1)
    inside = ((sims >= lo) & (sims <= hi)).mean(0)  # (n,) per order statistic
    assert qq["order"] == list(range(1, n + 1))
    assert np.all(np.abs(inside - 0.95) < 0.015)


def test_qq_points_keep_the_largest_and_thin_the_rest():
    qq = qq_points(np.random.default_rng(3).exponential(size=5000), points=100)
    assert len(qq["order"]) == 100 and qq["order"][-50:] == list(range(4951, 5001))
    assert qq["order"][0] == 1 and qq["n"] == 5000


class Gaussian(torch.nn.Module):
    """N(s_0, 0.5²) quantiles: a base for a GPD tail."""

    kind, fixed_levels, n_actions = "gauss", None, 1

    def quantiles(self, s, alphas, a_cond=None):
        z = torch.special.ndtri(torch.as_tensor(alphas, dtype=torch.float64))
        return (s[:, :1].double() + 0.5 * z[None])[..., None]  # (N, L, 1)

    def quantiles_at(self, s, u, a_cond=None):
        return s[:, :1].double() + 0.5 * torch.special.ndtri(u.double())


def _tailed(xi: float) -> GPDTail:
    # the exceedance rate equal to its nominal level: the tail is the GPD itself beyond
    side = {"xi": xi, "beta": 0.4, "rate": 0.01, "exceedances": 100, "nominal": 0.01}
    return GPDTail(
        Gaussian(),
        {
            "kind": "gpd",
            "lower": 0.01,
            "inner": 0.05,
            "upper": 0.99,
            "dims": [{"lower": side, "upper": side}],
        },
    )


def test_gpd_tail_params_are_its_threshold_scale_and_shape_at_each_state():
    tail = _tailed(0.2)
    s = torch.rand(50, 5, dtype=torch.float64)
    params = tail.tail_params(s)
    assert set(params) == {(0, "lower"), (0, "upper")}
    base = Gaussian().quantiles(s, [0.01, 0.05, 0.95, 0.99])[:, :, 0]
    threshold, sigma, xi, rate = params[(0, "lower")]
    assert torch.allclose(threshold, base[:, 0]) and rate == 0.01
    assert torch.allclose(sigma, 0.4 * (base[:, 1] - base[:, 0])) and bool((xi == 0.2).all())
    threshold, sigma, _, _ = params[(0, "upper")]
    assert torch.allclose(threshold, base[:, 3])
    assert torch.allclose(sigma, 0.4 * (base[:, 3] - base[:, 2]))


def test_tail_score_of_a_gpd_tail_on_its_own_draws_passes_and_on_others_fails():
    g = torch.Generator().manual_seed(0)
    s = torch.rand(60_000, 5, generator=g, dtype=torch.float64)
    a = _tailed(0.3).sample(s, 1, generator=g)[:, 0].numpy()  # (N, 1)
    entries = {}
    for xi in (0.3, -0.3):
        score = TailScore.of(_tailed(xi), len(s))
        for i in range(0, len(s), 25_000):  # in batches, as the evaluation streams
            part = slice(i, i + 25_000)
            rows = np.arange(len(s))[part] // 100
            score.add(s[part], a[part], VehicleBlocks.of(rows, rows.max() + 1))
        entries[xi] = score.entry(len(s) // 100, ["a_lon"])["a_lon"]
    for side in ("lower", "upper"):
        good, bad = entries[0.3][side], entries[-0.3][side]
        assert good["exceedances"] == pytest.approx(600, rel=0.15)
        assert good["ks"]["p_value"] > 0.01 and bad["ks"]["p_value"] < 1e-6
        assert good["xi"]["0.5"] == pytest.approx(0.3) and good["xi"]["states"] == 60_000
        assert good["qq"]["n"] == good["exceedances"]
    assert entries[-0.3]["upper"]["past_endpoint"] > 0  # beyond a xi < 0 tail's end


def test_models_without_tails_get_no_tail_score():
    assert TailScore.of(GaussianModel(), 10) is None


def test_cli_evaluate_writes_the_evidence_in_every_format(tmp_path):
    data = make_prepared(tmp_path, vehicles=300, rows=20)
    # in-process (tailq.cli.main): the CLI's config and output lines without three interpreters
    # thresholds at 0.02 / 0.98: two epochs leave the 0.01 quantile too wide for the held-out
    # fit part's 10 exceedances (tail.min_exceedances)
    run = last_output(
        run_main(
            "train",
            f"dataset={data}",
            "model=dgp",
            "tail=gpd",
            "tail.lower=0.02",
            "tail.upper=0.98",
            "tail.inner=0.05",
            "tail.min_exceedances=10",
            "trainer.epochs=2",
            "model.hparams.hidden=8",
            "model.hparams.depth=1",
            "progress=false",
            f"paths.root={tmp_path}",
            cwd=tmp_path,
        )
    )
    proc = run_main(
        "evaluate",
        f"run={run}",
        "bootstrap.n=0",
        "crps_grid=0",
        "figures.formats=[png,pdf]",
        "progress=false",
        f"paths.root={tmp_path}",
        cwd=tmp_path,
    )
    out = last_output(proc)
    methods = json.loads((out / "metrics.json").read_text())["methods"]
    assert [m["name"] for m in methods] == ["DGP", "DGP+GPD"]
    for m in methods:
        assert set(m["exceedance"]["per_dim"]["a_lon"]) >= {"1e-05", "0.0001", "0.9999", "0.99999"}
    assert methods[0]["tail"] is None
    tail = methods[1]["tail"]["a_lon"]
    assert set(tail) == {"lower", "upper"} and tail["lower"]["ks"]["statistic"] >= 0
    for name in ("tail_qq_a_lon_lower", "tail_qq_a_lon_upper", "pinball-1d", "calibration-1d"):
        assert (out / f"{name}.png").read_bytes()[:4] == b"\x89PNG"
        assert (out / f"{name}.pdf").read_bytes()[:4] == b"%PDF"
    table = (out / "table.md").read_text()
    assert "**Exceedances 1d" in table and "**GPD tails 1d" in table
    assert "Exceedances 1d" in proc.stdout and "GPD tails 1d" in proc.stdout
    report = last_output(
        run_main(
            "report",
            f"runs=[{out}]",
            "figures.formats=[pdf]",
            f"paths.root={tmp_path}",
            cwd=tmp_path,
        )
    )
    readme = (report / "README.md").read_text()
    assert "[`tail_qq_a_lon_lower.pdf`](tail_qq_a_lon_lower.pdf)" in readme
    assert not list(report.glob("*.png"))
