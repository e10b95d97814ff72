"""Tests of ``tailq evaluate`` / ``tailq report``: scoring, oracle ratio, tables, CLI end to end."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from conftest import norm_ppf

from tailq.data.dataset import SCHEMA_VERSION, SPLIT_FILES, file_digest
from tailq.data.features import ACTION_SETS, FEATURE_SETS
from tailq.errors import TailqError
from tailq.evaluation import tables
from tailq.evaluation.evaluate import evaluate_methods
from tailq.evaluation.options import BootstrapConfig
from tailq.evaluation.plan import Method, Settings
from tailq.evaluation.scoring import score_dataset
from tailq.evaluation.sources import find_runs, load_methods

ROOT = Path(__file__).resolve().parent.parent


def _truth(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Location and scale (m/s²) of the Gaussian known-truth law a | s, each (N, D)."""
    mu = 0.5 - 0.1 * s[:, [1]]  # thw drives the mean
    sigma = 0.2 + 0.05 * s[:, [3]] / 30.0
    return mu, sigma


def make_prepared(
    root: Path,
    feature_set: str = "1d",
    vehicles: int = 40,
    rows: int = 25,
    seed: int = 0,
    override_every: int = 0,
) -> Path:
    """A prepared dataset whose actions follow :func:`_truth` (both dims for 2d)."""
    rng = np.random.default_rng(seed)
    feats, acts = list(FEATURE_SETS[feature_set]), list(ACTION_SETS[feature_set])
    n = vehicles * rows
    s = np.column_stack(
        [
            rng.uniform(5, 60, n),
            rng.uniform(0.3, 3, n),
            rng.normal(0, 0.1, n),
            rng.uniform(10, 35, n),
            rng.uniform(10, 35, n),
        ]
        + [rng.integers(0, 3, n).astype(float) for _ in feats[5:]]
    )
    mu, sigma = _truth(s)
    a = mu + sigma * rng.standard_normal((n, len(acts)))
    frame = pd.DataFrame(s, columns=feats).assign(**{k: a[:, j] for j, k in enumerate(acts)})
    frame.insert(0, "recording_id", np.repeat(np.arange(vehicles) % 3 + 1, rows).astype("int32"))
    frame.insert(1, "vehicle_id", np.repeat(np.arange(vehicles), rows).astype("int32"))
    frame["override"] = (np.arange(n) % override_every == 0) if override_every else False
    path = root / f"prepared-{feature_set}-{seed}"
    path.mkdir(parents=True)
    for split in ("train", "val", "test"):
        pq.write_table(pa.Table.from_pandas(frame, preserve_index=False), path / f"{split}.parquet")
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "fingerprint": f"fp{feature_set}{seed}",
        "feature_set": feature_set,
        "features": [{"name": f, "unit": "-"} for f in feats],
        "actions": [{"name": a_, "unit": "m/s^2"} for a_ in acts],
        "norm": {
            "features": {
                f: {"mean": float(frame[f].mean()), "std": float(frame[f].std())} for f in feats
            },
            "actions": {a_: {"mean": 0.0, "std": 0.3} for a_ in acts},
        },
        "rows": {"train": n, "val": n, "test": n},
        "oracle": None,
        # load_prepared refuses a dataset whose split files do not match these digests
        "outputs": {name: file_digest(path / name) for name in SPLIT_FILES},
    }
    (path / "manifest.json").write_text(json.dumps(manifest))
    return path


class GaussianOracle:
    """The exact quantiles of :func:`_truth`, in the oracle interface (numpy)."""

    def quantiles(self, features, alphas, a_cond=None, feature_set="1d"):
        mu, sigma = _truth(features)
        d = len(ACTION_SETS[feature_set])
        z = norm_ppf(np.asarray(alphas))[None, :, None]  # (1, L, 1)
        return np.repeat(mu[:, None] + sigma[:, None] * z, d, axis=2)[..., :d]


class GaussianModel(torch.nn.Module):
    """A stand-in model: :func:`_truth` with its scale multiplied by ``inflate``."""

    kind = "gauss"
    fixed_levels = None

    def __init__(self, inflate: float = 1.0, shift: float = 0.0, d: int = 1) -> None:
        super().__init__()
        self.inflate, self.shift, self.n_actions = inflate, shift, d

    def quantiles(self, s, alphas, a_cond=None):
        mu, sigma = (torch.as_tensor(x) for x in _truth(s.double().numpy()))
        z = torch.special.ndtri(torch.as_tensor(alphas, dtype=torch.float64))[None, :, None]
        q = mu[:, None] + self.shift + self.inflate * sigma[:, None] * z  # (N, L, 1)
        return q.expand(-1, -1, self.n_actions)


class FixedLevels(GaussianModel):
    """A stand-in QR: only its trained levels, kept in float32 as QR keeps them."""

    kind = "qr"

    def __init__(self, levels):
        super().__init__()
        self.trained = torch.tensor(levels)

    @property
    def fixed_levels(self):
        return self.trained.tolist()  # 0.95 comes back as 0.949999988

    def quantiles(self, s, alphas, a_cond=None):
        if not all(any(abs(a - x) < 1e-9 for x in self.fixed_levels) for a in alphas.tolist()):
            raise ValueError("untrained level")
        return super().quantiles(s, alphas, a_cond)


def _prepared(path):
    from tailq.data.dataset import load_prepared

    return load_prepared(path)


def test_oracle_as_model_has_ratio_one_and_misspecified_above(tmp_path):
    prepared = _prepared(make_prepared(tmp_path, vehicles=400, rows=50, override_every=7))
    methods = [
        Method("exact", GaussianModel()),
        Method("wide", GaussianModel(1.4)),
        Method("shifted", GaussianModel(shift=0.1)),
    ]
    settings = Settings(bootstrap=BootstrapConfig(n=50), crps_grid=19, batch_rows=3000)
    entries, oracle, diffs = score_dataset(prepared, methods, settings, GaussianOracle())
    exact, wide, shifted = entries
    for key, ratio in exact["oracle_ratio"].items():
        assert ratio["value"] == pytest.approx(1.0, abs=1e-6), key  # float32 levels
    for key, ratio in wide["oracle_ratio"].items():  # a wider law has the same median
        assert ratio["value"] > (1.0 - 1e-6 if key == "0.5" else 1.01), key
    assert all(r["value"] > 1.01 for r in shifted["oracle_ratio"].values())
    assert oracle["rows_excluded"] == len(range(0, 20_000, 7))
    assert oracle["rows"] + oracle["rows_excluded"] == 20_000
    assert (oracle["rows"], oracle["rows_excluded"]) == (exact["rows"], exact["rows_excluded"])
    # The exact model is calibrated: coverage within sampling error of nominal.
    for key, cov in exact["coverage"].items():
        assert abs(cov["error"]) < 4 * np.sqrt(float(key) * (1 - float(key)) / 20_000) + 1e-3
    assert exact["intervals"]["90%"]["coverage"] == pytest.approx(0.9, abs=0.01)
    assert exact["crossing_rate"] == 0.0
    assert exact["crps"]["value"] < min(wide["crps"]["value"], shifted["crps"]["value"])
    assert {(d["a"], d["b"]) for d in diffs} == {
        ("exact", "wide"),
        ("exact", "shifted"),
        ("wide", "shifted"),
    }
    d = next(d for d in diffs if d["b"] == "wide")
    # exact is better at every level but the median, where both are exact
    assert all(v["ci"][1] < 0 for k, v in d["pinball"].items() if k != "0.5")


def test_streaming_is_batch_size_invariant(tmp_path):
    prepared = _prepared(make_prepared(tmp_path, feature_set="2d", vehicles=30, rows=11))
    methods = [Method("m", GaussianModel(1.2, d=2))]
    one = score_dataset(
        prepared, methods, Settings(batch_rows=7, bootstrap=BootstrapConfig(n=20)), None
    )[0][0]
    big = score_dataset(
        prepared, methods, Settings(batch_rows=10_000, bootstrap=BootstrapConfig(n=20)), None
    )[0][0]
    assert one["vehicles"] == big["vehicles"] == 30
    for key in one["pinball"]:
        assert one["pinball"][key]["value"] == pytest.approx(big["pinball"][key]["value"])
        assert one["pinball"][key]["ci"] == pytest.approx(big["pinball"][key]["ci"])
    # 2d: the average over dims is the mean of the per-dim values
    for key, item in one["pinball"].items():
        per_dim = [one["pinball_per_dim"][a][key]["value"] for a in ("a_lon", "a_lat")]
        assert item["value"] == pytest.approx(np.mean(per_dim))


def test_fixed_level_model_is_scored_at_its_levels_only(tmp_path):
    prepared = _prepared(make_prepared(tmp_path))
    methods = [Method("QR", FixedLevels([0.05, 0.5, 0.95])), Method("any", GaussianModel())]
    entries, _, diffs = score_dataset(
        prepared, methods, Settings(bootstrap=BootstrapConfig(n=10)), None
    )
    qr = entries[0]
    assert qr["levels"] == [0.05, 0.5, 0.95] and set(qr["pinball"]) == {"0.05", "0.5", "0.95"}
    assert qr["crps"] is None and "only its trained levels" in qr["note"]
    assert list(qr["intervals"]) == ["90%"]
    assert set(diffs[0]["pinball"]) == {"0.05", "0.5", "0.95"} and diffs[0]["crps"] is None


def _table_metrics(rows: list[tuple[str, list[int] | None, float, float]]) -> dict:
    """A 1d metrics dict with one method entry per (name, table_rank, loss at 0.01, at 0.5)."""
    return {
        "intervals": {},
        "crps_grid": 9,
        "oracle": [],
        "methods": [
            {
                "name": n,
                "table_rank": rank,
                "feature_set": "1d",
                "actions": ["a_lon"],
                "pinball": {"0.01": {"value": v1}, "0.5": {"value": v2}},
                "coverage": {},
                "intervals": {},
                "crossing_rate": 0.0,
                "crps": None,
            }
            for n, rank, v1, v2 in rows
        ],
    }


def test_table_rows_follow_table_rank_then_the_unranked_in_given_order():
    # neither the given nor the alphabetical order; [0, 0] < [0, 1] < [1] compares lists
    metrics = _table_metrics(
        [
            ("zeta", [0, 1], 0.1, 0.1),
            ("mine", None, 0.1, 0.1),
            ("alpha", [1], 0.1, 0.1),
            ("beta", [0, 0], 0.1, 0.1),
            ("older", None, 0.1, 0.1),
        ]
    )
    want = ["beta", "zeta", "alpha", "mine", "older"]
    (table,) = tables.loss_tables(metrics, "1d")
    assert [name for name, _ in table.rows] == want
    assert [name for name, _ in tables.summary_table(metrics, "1d").rows] == want


def test_pinball_table_bold_is_column_minimum():
    metrics = _table_metrics(
        [
            ("AQF-nlsq", [0, 3, 1], 0.3, 0.1),
            ("QR", [0, 0, 0], 0.2, 0.4),
            ("DGP", [0, 1, 0], 0.25, 0.1),
        ]
    )
    (table,) = tables.loss_tables(metrics, "1d")
    assert [name for name, _ in table.rows] == ["QR", "DGP", "AQF-nlsq"]
    md = tables.to_markdown(table).splitlines()
    assert md[4] == "| QR | **0.200000** | 0.400000 |"
    assert md[5] == "| DGP | 0.250000 | **0.100000** |"  # ties are all bold
    assert md[6] == "| AQF-nlsq | 0.300000 | **0.100000** |"
    tex = tables.to_latex(table)
    assert r"QR & \textbf{0.200000} & 0.400000 \\" in tex
    assert r"AQF-nlsq & 0.300000 & \textbf{0.100000} \\" in tex
    assert r"\textbf{Methods} & \textbf{0.01} & \textbf{0.5} \\" in tex


def test_find_runs_rejects_non_runs(tmp_path):
    with pytest.raises(TailqError, match="neither a training run"):
        find_runs(tmp_path)
    with pytest.raises(TailqError, match="no such run"):
        find_runs(tmp_path / "absent")


def _fake_run(
    root: Path, name: str, kind: str, dataset: Path, table_rank: list[int] | None = None, **hparams
) -> Path:
    from tailq.models import Normalizer, build_model, save_model

    run = root / "sweep" / name
    run.mkdir(parents=True)
    torch.manual_seed(0)
    manifest = json.loads((dataset / "manifest.json").read_text())
    feats = [f["name"] for f in manifest["features"]]
    acts = [a["name"] for a in manifest["actions"]]
    norm = Normalizer.from_manifest(manifest["norm"], feats, acts)
    save_model(build_model(kind, len(feats), len(acts), norm, **hparams), run / "model.pt")
    (run / "summary.json").write_text(
        json.dumps(
            {
                "model": kind,
                "coupling": None,
                "feature_set": manifest["feature_set"],
                "dataset": str(dataset),
                "name": name,
                "levels": hparams.get("levels"),
                "table_rank": table_rank,
            }
        )
    )
    return run


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = os.environ | {"PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-m", "tailq.cli", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_cli_evaluate_and_report_end_to_end(tmp_path):
    pytest.importorskip("tailq.models")
    data = make_prepared(tmp_path, vehicles=20, rows=10)
    _fake_run(tmp_path, "DGP", "dgp", data, [0, 1, 0], hidden=8, depth=1)
    _fake_run(tmp_path, "QR", "qr", data, [0, 0, 0], hidden=8, depth=1, levels=[0.01, 0.5, 0.99])
    out = tmp_path / "out"
    proc = _cli(
        "evaluate",
        f"run={tmp_path / 'sweep'}",
        f"paths.root={out}",
        "bootstrap.n=20",
        "progress=false",
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    last = proc.stdout.strip().splitlines()[-1]
    assert last.startswith("output: ")
    eval_dir = Path(last.removeprefix("output: "))
    assert eval_dir.parent == out / "evaluate"
    names = {p.name for p in eval_dir.iterdir()}
    assert {
        "metrics.json",
        "table.csv",
        "table.md",
        "table.tex",
        "pinball-1d.png",
        "calibration-1d.png",
    } <= names
    assert not any(n.startswith(".") for n in names)  # no temporary files left
    metrics = json.loads((eval_dir / "metrics.json").read_text())
    assert [m["name"] for m in metrics["methods"]] == ["DGP", "QR"]  # runs in sorted order
    # the rank travels from summary.json into metrics.json, and the tables sort by it
    assert [m["table_rank"] for m in metrics["methods"]] == [[0, 1, 0], [0, 0, 0]]
    assert "0.001" in metrics["methods"][0]["pinball"]
    assert set(metrics["methods"][1]["pinball"]) == {"0.01", "0.5", "0.99"}
    table_md = (eval_dir / "table.md").read_text()
    assert table_md.index("| QR |") < table_md.index("| DGP |")

    proc = _cli("report", f"runs=[{eval_dir}]", f"paths.root={out}", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    report_dir = Path(proc.stdout.strip().splitlines()[-1].removeprefix("output: "))
    assert (report_dir / "table.md").read_text().index("| QR |") < (
        report_dir / "table.md"
    ).read_text().index("| DGP |")
    assert (report_dir / "pinball-1d.png").stat().st_size > 0


def test_runs_sharing_a_name_are_told_apart_by_their_directory(tmp_path):
    pytest.importorskip("tailq.models")
    data = make_prepared(tmp_path, vehicles=3, rows=3)
    runs = [_fake_run(tmp_path, d, "dgp", data, hidden=8, depth=1) for d in ("r1", "r2", "r3")]
    for run in runs[:2]:  # r1 and r2 are both called DGP
        summary = json.loads((run / "summary.json").read_text())
        (run / "summary.json").write_text(json.dumps(summary | {"name": "DGP"}))
    assert [m.name for m in load_methods(runs)] == ["DGP [r1]", "DGP [r2]", "r3"]


def test_other_dataset_must_have_the_same_features(tmp_path):
    pytest.importorskip("tailq.models")
    data = make_prepared(tmp_path, vehicles=3, rows=3)
    run = _fake_run(tmp_path, "DGP", "dgp", data, hidden=8, depth=1)
    other = make_prepared(tmp_path, feature_set="2d", vehicles=3, rows=3)
    methods = load_methods([run])
    with pytest.raises(TailqError, match="trained on features"):
        evaluate_methods(methods, Settings(bootstrap=BootstrapConfig(n=0)), dataset=other)
    metrics = evaluate_methods(
        methods, Settings(bootstrap=BootstrapConfig(n=0), crps_grid=0), dataset=data
    )
    assert metrics["methods"][0]["crps"] is None
    assert metrics["methods"][0]["pinball"]["0.5"]["ci"] == [None, None]


def _hand_pinball(a: np.ndarray, q: np.ndarray, alpha: float) -> float:
    """The mean pinball loss of one level, written out independently of tailq.evaluation.metrics."""
    d = a - q
    return float(np.mean(np.maximum(alpha * d, (alpha - 1) * d)))


class LonConditioned(torch.nn.Module):
    """A stand-in 2d model whose lateral quantile is ``a_lon + 0.3 z_alpha``: only right when
    scoring conditions it on the true longitudinal action."""

    kind = "cond"
    fixed_levels = None

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("anchor", torch.zeros((), dtype=torch.float64))  # score in float64

    def quantiles(self, s, alphas, a_cond=None):
        if a_cond is None:
            raise ValueError("a 2d model needs a_cond")
        z = 0.3 * torch.special.ndtri(alphas)[None, :]  # (1, L)
        lon = (0.35 + z).expand(len(s), -1)
        lat = a_cond[:, :1] + z
        return torch.stack([lon, lat], dim=-1)  # (N, L, 2)


def test_lateral_is_scored_conditional_on_the_true_longitudinal_action(tmp_path):
    path = make_prepared(tmp_path, feature_set="2d", vehicles=40, rows=25)
    prepared = _prepared(path)
    settings = Settings(
        bootstrap=BootstrapConfig(n=0), crps_grid=9, batch_rows=333
    )  # several batches
    (entry,), _, _ = score_dataset(prepared, [Method("cond", LonConditioned())], settings, None)
    test = pd.read_parquet(path / "test.parquet")
    lon, lat = test["a_lon"].to_numpy(), test["a_lat"].to_numpy()
    for alpha in settings.levels:
        key, z = f"{alpha:g}", 0.3 * float(norm_ppf(alpha))
        want_lat = _hand_pinball(lat, lon + z, alpha)
        want_lon = _hand_pinball(lon, np.full_like(lon, 0.35 + z), alpha)
        assert entry["pinball_per_dim"]["a_lat"][key]["value"] == pytest.approx(
            want_lat, rel=1e-9
        ), key
        assert entry["pinball_per_dim"]["a_lon"][key]["value"] == pytest.approx(
            want_lon, rel=1e-9
        ), key
        # Guard the test itself: conditioning on zeros instead scores apart by far more than
        # the tolerance above (by ~4% in the tails, where the quantile sits below most rows).
        unconditioned = _hand_pinball(lat, np.full_like(lat, z), alpha)
        assert abs(unconditioned - want_lat) > 0.01 * want_lat, key


class CrossesOnKnownRows(torch.nn.Module):
    """A stand-in 2d model whose quantiles are exact except on two known row sets: where
    ``thw > 1.8`` the lateral quantiles decrease across all levels, and where ``dhw < 15`` the
    longitudinal 0.999 quantile dips below the 0.99 one (a single adjacent crossing)."""

    kind = "crossing"
    fixed_levels = None

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("anchor", torch.zeros((), dtype=torch.float64))

    def quantiles(self, s, alphas, a_cond=None):
        mu, sigma = (torch.as_tensor(x) for x in _truth(s.numpy()))
        z = torch.special.ndtri(alphas)[None, :]  # (1, L)
        lon = mu + sigma * z
        lat = torch.where(s[:, 1:2] > 1.8, mu - sigma * z, mu + sigma * z)
        top = torch.isclose(alphas, torch.tensor(0.999, dtype=alphas.dtype))[None, :]
        lon = torch.where(top & (s[:, 0:1] < 15.0), lon - 10.0, lon)
        return torch.stack([lon, lat], dim=-1)


def test_crossing_rate_counts_rows_crossing_in_any_dimension(tmp_path):
    path = make_prepared(tmp_path, feature_set="2d", vehicles=40, rows=25)
    settings = Settings(bootstrap=BootstrapConfig(n=0), crps_grid=9, batch_rows=256)
    methods = [Method("crossing", CrossesOnKnownRows()), Method("exact", GaussianModel(d=2))]
    (crossing, exact), _, _ = score_dataset(_prepared(path), methods, settings, None)
    test = pd.read_parquet(path / "test.parquet")
    lat_rows, lon_rows = (test["thw"] > 1.8).to_numpy(), (test["dhw"] < 15.0).to_numpy()
    want = float(np.mean(lat_rows | lon_rows))
    # Both sets are sizeable and overlap only in part, so the OR over dims is what is counted.
    assert 0.2 < lat_rows.mean() < 0.6 and 0.05 < lon_rows.mean() < 0.3
    assert (lat_rows & ~lon_rows).any() and (lon_rows & ~lat_rows).any()
    assert crossing["crossing_rate"] == pytest.approx(want, abs=1e-12)
    assert exact["crossing_rate"] == 0.0
