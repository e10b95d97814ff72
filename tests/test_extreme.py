"""Extreme levels: the oracle is exact out to 1e-5 / 0.99999, and evaluate scores the quantile
error against it at any level."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import TINY_DATA, last_output, norm_ppf, run_cli
from test_evaluate import GaussianModel, GaussianOracle, _prepared, _truth, make_prepared

from tailq.config import compose
from tailq.data.synthetic.model import (
    lat_components,
    lon_components,
    oracle_quantile_lat,
    oracle_quantile_lon,
    sample_lon,
)
from tailq.evaluation.options import BootstrapConfig
from tailq.evaluation.plan import Method, Settings
from tailq.evaluation.scoring import score_dataset

EXTREME = [float(x) for x in compose("train", ["quantiles=extreme"]).quantiles.levels]
# free flow at 30 m/s; and a close, closing follower (the braking component dominates)
STATES = np.array([[30.0, 1.0, 0.0, 30.0, 30.0], [8.0, 0.5, 0.2, 16.0, 12.0]])


def _binomial_tails(k: int, n: int, p: float) -> tuple[float, float]:
    """Exact ``P(X <= k)`` and ``P(X >= k)`` of X ~ Binomial(n, p), summed over the pmf within
    12 sd of the mean (the mass beyond is below 1e-30)."""
    sd = math.sqrt(n * p * (1 - p))
    lo, hi = max(0, int(n * p - 12 * sd) - 1), min(n, int(n * p + 12 * sd) + 2)
    ks = torch.arange(lo, hi + 1, dtype=torch.float64)
    log_pmf = (
        math.lgamma(n + 1)
        - torch.lgamma(ks + 1)
        - torch.lgamma(n - ks + 1)
        + ks * math.log(p)
        + (n - ks) * math.log1p(-p)
    )
    pmf = log_pmf.exp()
    return float(pmf[ks <= k].sum()), float(pmf[ks >= k].sum())


MC_DRAWS, MC_CHUNK = 12_000_000, 2_000_000  # 120 draws expected below the 1e-5 quantile
MC_TAIL = 1e-6  # each side's false-failure probability, per state and level


@pytest.mark.parametrize("row", [0, 1])
def test_oracle_matches_monte_carlo_of_the_sampler_at_extreme_levels(row: int):
    q = oracle_quantile_lon(STATES[row : row + 1], EXTREME)[0]  # (L,) m/s^2
    rng, below = np.random.default_rng(row), np.zeros(len(q), np.int64)
    for _ in range(MC_DRAWS // MC_CHUNK):
        draws = sample_lon(np.repeat(STATES[row : row + 1], MC_CHUNK, axis=0), rng)
        below += (draws[:, None] <= q[None, :]).sum(axis=0)
    for alpha, hits in zip(EXTREME, below.tolist(), strict=True):
        # exact binomial tails: at 1e-5, 120 expected, 72..176 accepted (the normal bound of
        # 4e6 draws accepted 8..72 of 40)
        low_tail, high_tail = _binomial_tails(hits, MC_DRAWS, alpha)
        assert min(low_tail, high_tail) > MC_TAIL, (alpha, hits, low_tail, high_tail)


def _mixture_tail(s: np.ndarray, x: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """``P(A <= x)``, or ``P(A > x)`` where ``upper``, of the longitudinal law written out
    apart from the oracle's CDF (which its bisection inverts): an asymmetric Laplace core
    (mass left / (left + right) below its mode) and a logistic braking component of weight p.
    s (N, 5), x and upper (N, L)."""
    c = {k: v[:, None] for k, v in lon_components(s).items()}
    below = c["left"] / (c["left"] + c["right"])
    z = x - c["mu"]
    core_cdf = np.where(
        z < 0,
        below * np.exp(np.minimum(z, 0) / c["left"]),
        1 - (1 - below) * np.exp(-np.maximum(z, 0) / c["right"]),
    )
    core_sf = np.where(
        z < 0,
        1 - below * np.exp(np.minimum(z, 0) / c["left"]),
        (1 - below) * np.exp(-np.maximum(z, 0) / c["right"]),
    )
    t = (x - c["loc"]) / c["scale"]
    brake_cdf, brake_sf = 1 / (1 + np.exp(-t)), 1 / (1 + np.exp(t))
    return np.where(
        upper,
        (1 - c["p"]) * core_sf + c["p"] * brake_sf,
        (1 - c["p"]) * core_cdf + c["p"] * brake_cdf,
    )


def test_oracle_is_exact_in_the_far_tails():
    rng = np.random.default_rng(0)
    s = np.column_stack(
        [
            rng.uniform(3, 80, 500),
            rng.uniform(0.2, 4, 500),
            rng.uniform(-0.3, 0.5, 500),
            rng.uniform(5, 40, 500),
            rng.uniform(5, 40, 500),
            rng.integers(0, 3, 500),
            rng.integers(0, 3, 500),
        ]
    ).astype(float)
    alphas = np.array(EXTREME)
    # the mixture's quantile puts exactly alpha below it (1 - alpha above), relative to that
    # tail's mass, by a CDF written apart from the one the bisection inverts
    q = oracle_quantile_lon(s[:, :5], alphas)  # (N, L)
    upper = np.broadcast_to(alphas > 0.5, q.shape)
    tail = np.minimum(alphas, 1 - alphas)
    np.testing.assert_allclose(_mixture_tail(s[:, :5], q, upper) / tail, 1.0, atol=1e-5)
    assert np.all(np.diff(q, axis=1) > 0)
    # the lateral law is Laplace: its tails are analytic
    a_lon = rng.normal(0, 1, 500)
    c = lat_components(s, a_lon)
    lower = c["loc"][:, None] + c["scale"][:, None] * np.log(2 * alphas[None, :3])
    upper = c["loc"][:, None] - c["scale"][:, None] * np.log(2 * (1 - alphas[None, 3:]))
    np.testing.assert_allclose(
        oracle_quantile_lat(s, a_lon, alphas), np.concatenate([lower, upper], axis=1), rtol=1e-9
    )


@pytest.mark.parametrize("feature_set", ["1d", "2d"])
def test_quantile_error_is_the_mean_distance_to_the_exact_quantile(
    feature_set: str, tmp_path: Path
):
    prepared = _prepared(
        make_prepared(tmp_path, feature_set, vehicles=60, rows=20, override_every=5)
    )
    levels = [*EXTREME[:3], 0.5, *EXTREME[3:]]
    methods = [
        Method("exact", GaussianModel(d=len(prepared.action_names))),
        Method("shifted", GaussianModel(shift=0.1, d=len(prepared.action_names))),
        Method("wide", GaussianModel(1.4, d=len(prepared.action_names))),
    ]
    entries, _, _ = score_dataset(
        prepared,
        methods,
        Settings(levels=levels, bootstrap=BootstrapConfig(n=30), crps_grid=0),
        GaussianOracle(),
    )
    exact, shifted, wide = entries
    test = prepared.frame("test")
    clean = ~test["override"].to_numpy(bool)
    sigma = _truth(test[prepared.feature_names].to_numpy())[1][clean, 0]  # (N,) m/s^2
    # the models see float32 levels: 0.99999 is 0.99998999, 5e-5 m/s^2 lower at this tail
    for alpha in levels:
        key = f"{alpha:g}"
        assert exact["quantile_error"][key]["value"] < 1e-4
        assert shifted["quantile_error"][key]["value"] == pytest.approx(0.1, abs=1e-4)
        # |1.4 sigma z(float32 alpha) - sigma z(alpha)|, over the rows the oracle governs
        z32, z = norm_ppf(np.array([np.float32(alpha), alpha], dtype=np.float64))
        want = sigma.mean() * abs(1.4 * z32 - z)
        got = wide["quantile_error"][key]
        assert got["value"] == pytest.approx(want, rel=1e-6, abs=1e-8), key
        assert got["ci"][0] <= got["value"] <= got["ci"][1]
        for name in prepared.action_names:
            assert wide["quantile_error_per_dim"][name][key]["value"] == pytest.approx(
                want, rel=1e-6, abs=1e-8
            )


def test_train_and_evaluate_at_extreme_levels_from_the_cli(tmp_path: Path):
    import torch

    from tailq.data.dataset import load_prepared
    from tailq.data.synthetic.model import oracle_from_manifest
    from tailq.models import load_model

    run = last_output(
        run_cli(
            "train",
            *TINY_DATA,
            "model=qr",
            "quantiles=extreme",
            "trainer.epochs=1",
            "progress=false",
            f"paths.root={tmp_path}",
            cwd=tmp_path,
        )
    )
    out = last_output(
        run_cli(
            "evaluate",
            f"run={run}",
            "quantiles=extreme",
            "bootstrap.n=10",
            "figures=false",
            "progress=false",
            f"paths.root={tmp_path}",
            cwd=tmp_path,
        )
    )
    (method,) = json.loads((out / "metrics.json").read_text())["methods"]
    keys = [f"{a:g}" for a in EXTREME]
    assert set(method["quantile_error"]) == set(keys)
    # the mean distance to the exact quantile over the test rows the oracle governs, recomputed
    prepared = load_prepared(json.loads((run / "summary.json").read_text())["dataset"])
    test = prepared.frame("test")
    s, a = (test[c].to_numpy() for c in (prepared.feature_names, prepared.action_names))
    clean = ~test["override"].to_numpy(bool)
    q = load_model(run / "model.pt").quantiles(torch.tensor(s, dtype=torch.float32), EXTREME)
    exact = oracle_from_manifest(prepared.manifest).quantiles(s, np.array(EXTREME), a, "1d")
    want = np.abs(q.detach().double().numpy() - exact)[clean].mean(axis=(0, 2))  # (L,)
    for key, w in zip(keys, want, strict=True):
        assert method["quantile_error"][key]["value"] == pytest.approx(w, rel=1e-4), key
    table = (out / "table.md").read_text()
    assert "quantile error" in table and "| 1e-05 | 0.0001 | 0.001 | 0.999 |" in table


def test_evaluate_says_why_a_model_lacks_extreme_levels(tmp_path: Path):
    run = last_output(
        run_cli(
            "train",
            *TINY_DATA,
            "model=qr",
            "quantiles=tails",
            "trainer.epochs=1",
            "progress=false",
            f"paths.root={tmp_path}",
            cwd=tmp_path,
        )
    )
    proc = run_cli(
        "evaluate",
        f"run={run}",
        "quantiles=extreme",
        "bootstrap.n=0",
        "figures=false",
        "progress=false",
        f"paths.root={tmp_path}",
        cwd=tmp_path,
    )
    (method,) = json.loads((last_output(proc) / "metrics.json").read_text())["methods"]
    assert set(method["quantile_error"]) == {"0.001", "0.999"}
    (note,) = [x for x in proc.stdout.splitlines() if x.startswith("note: QR:")]
    assert "not at [1e-05, 0.0001, 0.9999, 0.99999]" in note and "tail=gpd" in note
    assert method["note"] in note


def test_qr_between_and_beyond_its_levels_is_flat_outside_them():
    import torch

    from tailq.models import Normalizer, build_model

    torch.manual_seed(0)
    qr = build_model(
        "qr",
        5,
        1,
        Normalizer([0.0] * 5, [1.0] * 5, [0.0], [1.0]),
        levels=[0.001, 0.5, 0.999],
        hidden=8,
        depth=1,
    )
    s = torch.randn(50, 5)
    knots = qr.quantiles(s, [0.001, 0.5, 0.999])[:, :, 0].sort(-1).values  # (N, 3)
    for u, want in (
        (1e-5, knots[:, 0]),
        (0.99999, knots[:, 2]),
        (0.2505, (knots[:, 0] + knots[:, 1]) / 2),
    ):  # halfway in alpha
        got = qr.quantiles_at(s, torch.full((50, 1), u))[:, 0]
        assert torch.allclose(got, want, atol=1e-5), u
