"""Conformal calibration: its finite-sample rank, its guarantee over vehicles, what it is fitted on,
and the rows evaluate scores (docs/models.md, docs/metrics.md)."""

from __future__ import annotations

import json
from collections import Counter
from fractions import Fraction
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from conftest import TINY_DATA, compose, norm_cdf, norm_ppf
from test_evaluate import GaussianModel, GaussianOracle, _prepared, _truth, make_prepared

from tailq import train as train_module
from tailq.data.dataset import SPLIT_FILES, file_digest
from tailq.errors import TailqError
from tailq.evaluation.options import BootstrapConfig
from tailq.evaluation.plan import Method, Settings
from tailq.evaluation.scoring import score_dataset
from tailq.models.conformal import conformal_shift, fit_calibration

torch.set_num_threads(1)  # thousands of small calibrations: threads only lose under load
LEVELS = (0.001, 0.01, 0.05, 0.1, 0.25, 0.3, 0.49, 0.5, 0.51, 0.75, 0.9, 0.95, 0.99, 0.999)


def _brute_rank(n: int, alpha: float) -> int | None:
    """The order statistic of ``n`` exchangeable residuals that a new one is at or below with
    probability (its rank over n + 1) at least ``alpha`` (upper levels, the smallest such),
    or strictly below with probability at most ``alpha`` (lower levels, the largest); None if
    no order statistic qualifies. Exact rationals, every k tried."""
    level = Fraction(str(alpha))
    ks = np.arange(1, n + 1)
    ok = (
        ks * level.denominator >= level.numerator * (n + 1)
        if alpha >= 0.5
        else ks * level.denominator <= level.numerator * (n + 1)
    )
    if not ok.any():
        return None
    return int(ks[ok].min() if alpha >= 0.5 else ks[ok].max())


class Zero(torch.nn.Module):
    """A base model whose every quantile is 0: the residuals are the actions."""

    def quantiles(self, s, alphas, a_cond=None):
        return torch.zeros(len(s), len(alphas), 1, dtype=torch.float64)


def test_the_shift_is_the_order_statistic_brute_force_gives_at_lower_and_upper_levels():
    rng = np.random.default_rng(0)
    for n in [*range(1, 2100, 13), 98, 99, 100, 998, 999, 1000, 1998, 1999]:
        r = rng.permutation(n) + 1.0  # the k-th smallest residual is k
        for alpha in LEVELS:
            want = _brute_rank(n, alpha)
            if want is None:
                with pytest.raises(TailqError, match="cannot calibrate level"):
                    conformal_shift(r, alpha)
            else:
                assert conformal_shift(r, alpha) == want, (n, alpha)


def test_the_shifted_quantile_covers_exactly_its_rank_over_n_plus_one():
    # Residuals N(0.5, 1) (a biased base): a shift c covers a new row with probability
    # Phi(c - 0.5) exactly, so the mean over draws is k / (n + 1) up to Monte Carlo error
    # (Beta(k, n + 1 - k)); a rank off by one moves it by 1 / (n + 1) = 10-14 standard errors.
    rng = np.random.default_rng(1)
    draws = 1500
    for n in (998, 999):  # (n + 1) alpha fractional and whole: floor and ceil differ, or not
        r = rng.standard_normal((draws, n)) + 0.5
        for alpha in (0.01, 0.05, 0.95, 0.99):
            cov = norm_cdf(np.array([conformal_shift(x, alpha) for x in r]) - 0.5)
            k = _brute_rank(n, alpha)
            se = np.sqrt(k * (n + 1 - k) / ((n + 1) ** 2 * (n + 2)) / draws)
            assert abs(cov.mean() - k / (n + 1)) < 4 * se, (n, alpha)
            # the guarantee: at least alpha above the median, at most alpha below
            assert (cov.mean() - alpha) * (1 if alpha >= 0.5 else -1) > -4 * se, (n, alpha)


def _clustered(
    rng: np.random.Generator, vehicles: int
) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
    """Rows (s, a, vehicle) of ``vehicles`` drivers with a strong per-driver effect:
    a = b_v + e, b_v ~ N(0, 3^2), e ~ N(0, 1), 1 to 99 rows each."""
    counts = rng.integers(1, 100, vehicles)
    vehicle = np.repeat(np.arange(vehicles), counts)
    a = rng.normal(0, 3, vehicles)[vehicle] + rng.standard_normal(len(vehicle))
    return torch.zeros(len(a), 5), torch.from_numpy(a)[:, None], vehicle


def test_vehicle_calibration_covers_a_new_vehicle_with_its_textbook_spread_on_clustered_data():
    # A new vehicle's random row is N(0, 10) whatever its row count: the shift c covers it
    # with probability Phi(c / sqrt(10)), which over calibration draws must be
    # Beta(k, n + 1 - k) with n = the vehicles. Pooling every row (calibrate.unit=row, the
    # old scheme) misses: 0.9880 at 0.99 and 0.0118 at 0.01 (9-10 standard errors off), with
    # 6x the spread ~10,000 exchangeable rows would have.
    rng = np.random.default_rng(2)
    n, draws, levels = 199, 1200, [0.01, 0.99]
    cov = []
    for seed in range(draws):
        s, a, vehicle = _clustered(rng, n)
        params = fit_calibration(
            Zero(),
            s,
            a,
            levels,
            ["dhw", "thw", "ttc_inv", "v_ego", "v_lead"],
            units=vehicle,
            seed=seed,
        )
        assert params["unit"] == "vehicle" and params["scores"] == n and params["rows"] == len(a)
        cov.append(norm_cdf(np.array(params["shifts"])[0, :, 0] / np.sqrt(10.0)))
    cov = np.array(cov)  # (draws, 2)
    for i, alpha in enumerate(levels):
        k = _brute_rank(n, alpha)  # 2 and 198: mean 0.01 and 0.99
        sd = np.sqrt(k * (n + 1 - k) / ((n + 1) ** 2 * (n + 2)))
        assert abs(cov[:, i].mean() - k / (n + 1)) < 4 * sd / np.sqrt(draws), alpha
        assert 0.85 < cov[:, i].std() / sd < 1.15, alpha


def _frame_rows(s: torch.Tensor, a: torch.Tensor) -> Counter:
    return Counter(map(tuple, torch.cat([s, a], 1).numpy().tolist()))


def test_calibration_rows_are_original_rows_of_held_out_vehicles_only(tmp_path: Path, monkeypatch):
    seen = {}
    real_fit, real_calibration = train_module.fit, train_module.fit_calibration

    def fit(model, train, *args, **kwargs):
        seen["fit"] = _frame_rows(*(t.cpu() for t in train))
        return real_fit(model, train, *args, **kwargs)

    def fit_calibration(model, s, a, *args, **kwargs):
        seen["calibration"] = _frame_rows(s, a)
        return real_calibration(model, s, a, *args, **kwargs)

    monkeypatch.setattr(train_module, "fit", fit)
    monkeypatch.setattr(train_module, "fit_calibration", fit_calibration)
    run = train_module.run(
        compose(
            "train",
            [
                *TINY_DATA,
                f"paths.root={tmp_path}",
                "balance=oversample",
                "model=dgp",
                "calibrate=conformal",
                "calibrate.fraction=0.5",
                "quantiles.levels=[0.25,0.5,0.75]",
                "trainer.epochs=1",
                "trainer.batch_size=128",
                "progress=false",
                "trainer.threads=1",
            ],
        )
    )
    summary = json.loads((run / "summary.json").read_text())
    prepared = _prepared(summary["dataset"])
    names = prepared.feature_names + prepared.action_names
    frame = prepared.frame("train")
    original = frame.iloc[: prepared.manifest["rows"]["train"]]
    assert len(frame) > len(original)  # oversampled
    rows = Counter(map(tuple, original[names].to_numpy(np.float32).tolist()))
    cal, fitted = seen["calibration"], seen["fit"]
    assert not set(cal) & set(fitted)  # nothing calibrated on was trained on
    assert set(cal) | set(fitted) == set(rows)  # and every original row is one of the two
    assert all(cal[x] <= rows[x] for x in cal)  # no repeat of oversampling calibrates
    in_cal = [x in cal for x in map(tuple, original[names].to_numpy(np.float32).tolist())]
    vehicles = original.loc[in_cal, ["recording_id", "vehicle_id"]].drop_duplicates()
    assert summary["calibration"]["rows"] == sum(cal.values()) == sum(in_cal)
    assert summary["calibration"]["unit"] == "vehicle"
    assert summary["calibration"]["scores"] == len(vehicles)  # one per calibration vehicle


def test_every_metric_leaves_the_override_rows_out(tmp_path: Path):
    path = make_prepared(tmp_path, vehicles=100, rows=20, override_every=5)
    test = pq.read_table(path / "test.parquet").to_pandas()
    test.loc[test["override"], "a_lon"] += 20.0  # far above every quantile
    pq.write_table(pa.Table.from_pandas(test, preserve_index=False), path / "test.parquet")
    manifest = json.loads((path / "manifest.json").read_text())
    manifest["outputs"] = {name: file_digest(path / name) for name in SPLIT_FILES}
    (path / "manifest.json").write_text(json.dumps(manifest))
    clean = test[~test["override"]]
    s, a = clean[[f["name"] for f in manifest["features"]]].to_numpy(), clean["a_lon"].to_numpy()
    mu, sigma = (x[:, 0] for x in _truth(s))
    levels = [0.01, 0.5, 0.99]
    settings = Settings(
        levels=levels, bootstrap=BootstrapConfig(n=0), crps_grid=0, intervals={}, batch_rows=333
    )
    for oracle in (GaussianOracle(), None):
        (entry,), oracle_entry, _ = score_dataset(
            _prepared(path), [Method("exact", GaussianModel())], settings, oracle
        )
        assert entry["rows"] == len(clean) and entry["rows_excluded"] == len(test) - len(clean)
        for alpha in levels:
            q = mu + sigma * norm_ppf(np.array([alpha]))[0]
            key = f"{alpha:g}"
            assert entry["coverage"][key]["value"] == pytest.approx(np.mean(a <= q), abs=1e-12)
            loss = np.maximum(alpha * (a - q), (alpha - 1) * (a - q)).mean()
            assert entry["pinball"][key]["value"] == pytest.approx(loss, rel=1e-6)
            if oracle is not None:
                assert entry["oracle_ratio"][key]["value"] == pytest.approx(1.0, abs=1e-6)
                assert oracle_entry["rows"] == entry["rows"]
    bad = make_prepared(tmp_path / "all", vehicles=3, rows=2, override_every=1)
    with pytest.raises(TailqError, match="every row of the test split is an override row"):
        score_dataset(_prepared(bad), [Method("exact", GaussianModel())], settings, None)
