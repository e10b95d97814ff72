"""The public API: tailq.load and Run, against the models' own outputs and independent checks."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from conftest import fixed_level_rollout, last_output, norm_cdf, run_cli, run_with_variants
from test_evaluate import make_prepared

import tailq
from tailq.data.dataset import load_prepared
from tailq.errors import TailqError
from tailq.evaluation.evaluate import evaluate_methods
from tailq.evaluation.options import BootstrapConfig
from tailq.evaluation.plan import Settings
from tailq.evaluation.sources import load_methods
from tailq.models import Normalizer, build_model, save_model
from tailq.models.conformal import fit_calibration
from tailq.models.tails import GPDTail, fit_tails

ROOT = Path(__file__).resolve().parent.parent
LEVELS = [0.01, 0.05, 0.25, 0.5, 0.75, 0.95, 0.99]
TAIL = {"lower": 0.01, "upper": 0.99, "inner": 0.05, "min_exceedances": 5}
KINDS = {
    "qr": {"levels": LEVELS, "hidden": 8, "depth": 1},
    "dgp": {"hidden": 8, "depth": 1},
    "aqf": {
        "transformer": "nlsq",
        "n_transforms": 2,
        "hidden": 8,
        "depth": 1,
        "made_hidden": 8,
        "made_depth": 1,
    },
}


def make_run(root: Path, data: Path, kind: str, variants: bool = True) -> Path:
    """A run directory as ``tailq train`` writes it, of a quickly fitted model on ``data``,
    with its GPD tail and conformal calibration fitted on the val split."""
    prepared = load_prepared(data)
    torch.manual_seed(0)
    norm = Normalizer.from_manifest(
        prepared.manifest["norm"], prepared.feature_names, prepared.action_names
    )
    model = build_model(
        kind, len(prepared.feature_names), len(prepared.action_names), norm, **KINDS[kind]
    )
    s, a = (torch.tensor(x, dtype=torch.float32) for x in prepared.arrays("train"))
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    for _ in range(150):  # a quick fit: quantiles near the data's, so that tails are fitted
        opt.zero_grad()
        model.loss(s, a).backward()
        opt.step()
    model.eval()
    run = root / f"{kind}-{prepared.feature_set}"
    run.mkdir(parents=True)
    save_model(model, run / "model.pt")
    s, a = (torch.tensor(x, dtype=torch.float32) for x in prepared.arrays("val"))
    summary = {
        "model": kind,
        "name": model.display_name,
        "feature_set": prepared.feature_set,
        "levels": LEVELS,
        "dataset": str(data),
        "table_rank": model.table_rank,
    }
    if variants:
        summary["tail"] = fit_tails(
            model, s, a, TAIL["lower"], TAIL["upper"], TAIL["inner"], TAIL["min_exceedances"]
        )
        summary["calibration"] = fit_calibration(model, s, a, LEVELS, prepared.feature_names)
    (run / "summary.json").write_text(json.dumps(summary))
    return run


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("api")
    data1 = make_prepared(root, "1d", vehicles=100, rows=30)
    data2 = make_prepared(root, "2d", vehicles=40, rows=25)
    out = {k: make_run(root, data1, k) for k in KINDS}
    out |= {f"{k}-2d": make_run(root, data2, k, variants=False) for k in ("qr", "aqf")}
    return out


def _states(run_dir: Path, n: int = 200) -> pd.DataFrame:
    summary = json.loads((run_dir / "summary.json").read_text())
    return pd.read_parquet(Path(summary["dataset"]) / "test.parquet").iloc[:n]


def _tensor(frame: pd.DataFrame, names) -> torch.Tensor:
    return torch.tensor(frame[list(names)].to_numpy(), dtype=torch.float32)


@pytest.mark.parametrize("kind", list(KINDS))
def test_each_family_in_gives_the_same_family_out_equal_to_the_model(runs, kind):
    run = tailq.load(runs[kind])
    frame = _states(runs[kind])
    s = _tensor(frame, run.feature_names)
    shuffled = frame[["override", *reversed(run.feature_names)]]  # any order, extras ignored
    shuffled.index = shuffled.index + 1000
    levels = [0.05, 0.5, 0.99]
    with torch.no_grad():
        want_q = run.base.quantiles(s, levels)  # (N, L, 1)
        u = torch.rand(len(s), 1, generator=torch.Generator().manual_seed(1))
        want_at = run.base.quantiles_at(s, u)  # (N, 1)

    got = run.quantiles(shuffled, levels)
    assert isinstance(got, pd.DataFrame) and list(got.index) == list(shuffled.index)
    assert list(got.columns) == ["a_lon@0.05", "a_lon@0.5", "a_lon@0.99"]
    np.testing.assert_allclose(got.to_numpy(), want_q[:, :, 0].numpy(), rtol=1e-5, atol=1e-6)
    arr = run.quantiles(s.numpy().astype(np.float64), levels)
    assert isinstance(arr, np.ndarray) and arr.shape == (len(s), 3, 1)
    np.testing.assert_allclose(arr, want_q.numpy(), rtol=1e-5, atol=1e-6)
    ten = run.quantiles(s, levels)
    assert isinstance(ten, torch.Tensor) and torch.equal(ten, want_q)
    assert run.quantiles(s).shape == (len(s), len(LEVELS), 1)  # default: the run's levels

    at = run.quantiles_at(shuffled, pd.Series(u[:, 0].numpy(), index=shuffled.index))
    assert list(at.columns) == ["a_lon"] and list(at.index) == list(shuffled.index)
    np.testing.assert_allclose(at.to_numpy(), want_at.numpy(), rtol=1e-5, atol=1e-6)
    assert torch.equal(run.quantiles_at(s, u), want_at)
    np.testing.assert_allclose(
        run.quantiles_at(s.numpy(), u[:, 0].numpy()), want_at.numpy(), rtol=1e-5, atol=1e-6
    )

    draws = run.sample(shuffled, 4, seed=3)
    assert draws.shape == (4 * len(s), 1) and draws.index.names == [None, "draw"]
    np.testing.assert_array_equal(
        draws.to_numpy().reshape(len(s), 4, 1), run.sample(s.numpy(), 4, seed=3)
    )  # seeded: reproducible
    assert isinstance(run.sample(s, 2), torch.Tensor) and run.sample(s, 2).shape == (len(s), 2, 1)
    assert isinstance(run.cdf(s, s[:, :1]), torch.Tensor)


@pytest.mark.parametrize("kind", list(KINDS))
def test_cdf_inverts_the_quantiles_and_matches_independent_computations(runs, kind):
    run = tailq.load(runs[kind])
    frame = _states(runs[kind], 40)
    X = frame[list(run.feature_names)].to_numpy()
    # cdf(quantiles_at(u)) = u, inside the trained levels for QR
    u = np.linspace(0.011, 0.989, len(X))
    np.testing.assert_allclose(run.cdf(X, run.quantiles_at(X, u))[:, 0], u, atol=2e-4)
    a = frame["a_lon"].to_numpy()
    got = run.cdf(frame, frame)["a_lon"].to_numpy()
    q = run.quantiles(X, LEVELS)[:, :, 0]  # (N, L)
    if kind == "qr":  # brute force: linear interpolation through the sorted knots
        want = [np.interp(a_i, np.sort(q_i), LEVELS) for a_i, q_i in zip(a, q, strict=True)]
        np.testing.assert_allclose(got, want, atol=1e-5)
    elif kind == "dgp":  # closed form from two of its quantiles
        sigma = run.quantiles(X, [norm_cdf(1.0)])[:, 0, 0] - q[:, 3]
        np.testing.assert_allclose(got, norm_cdf((a - q[:, 3]) / sigma), atol=1e-4)
    else:  # Monte Carlo: the share of the model's draws (its own generator) below a
        draws = run.sample(X, 20_000, seed=0)[:, :, 0]
        np.testing.assert_allclose(got, (draws <= a[:, None]).mean(1), atol=0.012)


def test_2d_shapes_columns_and_conditioning(runs):
    for kind in ("qr", "aqf"):
        run = tailq.load(runs[f"{kind}-2d"])
        frame = _states(runs[f"{kind}-2d"], 30)
        s = _tensor(frame, run.feature_names)
        a = _tensor(frame, run.action_names)
        levels = [0.05, 0.95]
        got = run.quantiles(frame, levels)
        assert list(got.columns) == ["a_lon@0.05", "a_lon@0.95", "a_lat@0.05", "a_lat@0.95"]
        arr = run.quantiles(s.numpy(), levels)
        assert arr.shape == (30, 2, 2)
        np.testing.assert_allclose(
            got.to_numpy(), arr.transpose(0, 2, 1).reshape(30, 4), rtol=1e-5, atol=1e-6
        )
        with torch.no_grad():
            for k, alpha in enumerate(levels):  # without given: a_lat at its own a_lon level
                own = run.base.quantiles(s, [alpha], a_cond=torch.tensor(arr[:, k]).float())
                np.testing.assert_allclose(arr[:, k, 1], own[:, 0, 1].numpy(), rtol=1e-5, atol=1e-6)
            given = run.base.quantiles(s, levels, a_cond=a)
        np.testing.assert_allclose(
            run.quantiles(s.numpy(), levels, given=frame), given.numpy(), rtol=1e-5, atol=1e-6
        )
        # cdf per dim, dim 1 conditional on the observed a_lon
        u = torch.full((30, 2), 0.3)
        u[:, 1] = torch.linspace(0.05, 0.95, 30)
        with torch.no_grad():
            a_lat = run.base.quantiles_at(s, u, a_cond=a)[:, 1]
        obs = torch.stack([a[:, 0], a_lat], -1)
        np.testing.assert_allclose(run.cdf(s, obs)[:, 1].numpy(), u[:, 1].numpy(), atol=2e-4)
        np.testing.assert_allclose(
            run.cdf(s, obs)[:, 0].numpy(), run.cdf(s.numpy(), a.numpy())[:, 0], rtol=1e-5, atol=1e-6
        )
        assert run.sample(frame, 3).shape == (90, 2)


@pytest.mark.parametrize("kind", list(KINDS))
def test_variants_are_what_evaluate_scores(runs, kind, tmp_path):
    levels = [0.001, 0.01, 0.5, 0.99, 0.999]
    metrics = evaluate_methods(
        load_methods([runs[kind]]), Settings(levels=levels, bootstrap=BootstrapConfig(n=0))
    )
    by_variant = {m["variant"]: m for m in metrics["methods"]}
    test = pd.read_parquet(
        Path(json.loads((runs[kind] / "summary.json").read_text())["dataset"]) / "test.parquet"
    )
    run = tailq.load(runs[kind])
    assert run.variants == ("gpd", "conformal")
    for variant, shown in (("gpd", "GPD"), ("conformal", "conformal")):
        v = tailq.load(runs[kind], variant=variant)
        assert v.name == f"{run.name}+{shown}" and v.summary["variant"] == shown
        entry = by_variant[shown]
        scored = [x for x in levels if x == 0.5 or f"{x:g}" in entry["pinball"]]
        q = v.quantiles(test, scored)
        for alpha in scored:
            diff = test["a_lon"].to_numpy() - q[f"a_lon@{alpha:g}"].to_numpy()
            pinball = np.maximum(alpha * diff, (alpha - 1) * diff).mean()
            assert entry["pinball"][f"{alpha:g}"]["value"] == pytest.approx(pinball, rel=1e-5)
    assert set(by_variant["GPD"]["pinball"]) == {f"{x:g}" for x in levels}
    # the GPD variant's per-row levels, cdf and draws agree with its quantiles, tails included
    gpd = tailq.load(runs[kind], variant="gpd")
    anchors = run.quantiles(test, [0.01, 0.05, 0.95, 0.99]).to_numpy()
    monotone = (np.diff(anchors, axis=1) > 0).all(1)  # a crossed QR has a flat, ambiguous tail
    X = test[monotone].iloc[:50]
    for alpha in (1e-4, 0.003, 0.25, 0.995, 0.9999):
        at = gpd.quantiles_at(X, alpha)["a_lon"].to_numpy()
        # per-row levels are float32, as the model's inputs: float32(0.9999) = 0.99989998
        np.testing.assert_allclose(
            at, gpd.quantiles(X, [alpha]).to_numpy()[:, 0], rtol=1e-3, atol=1e-5
        )
        np.testing.assert_allclose(gpd.cdf(X, at), alpha, rtol=1e-3)
    draws = gpd.sample(X.iloc[:3], 40_000, seed=1)["a_lon"].to_numpy().reshape(3, -1)
    q999 = gpd.quantiles(X.iloc[:3], [0.999]).to_numpy()
    assert (draws > q999).mean(1) == pytest.approx([0.001] * 3, abs=0.0006)
    assert isinstance(gpd.model, GPDTail)


def test_conformal_variant_predicts_its_calibrated_levels_only(runs):
    conf = tailq.load(runs["qr"], variant="conformal")
    X = _states(runs["qr"], 5)
    assert conf.levels == LEVELS and conf.quantiles(X).shape == (5, len(LEVELS))
    for call in (
        lambda: conf.quantiles_at(X, 0.5),
        lambda: conf.cdf(X, X),
        lambda: conf.sample(X, 2),
    ):
        with pytest.raises(TailqError, match=r"QR\+conformal has no .*use quantiles"):
            call()
    with pytest.raises(TailqError, match=r"predicts only the levels .*not \[0.3\]"):
        conf.quantiles(X, [0.3])


def test_bad_inputs_are_one_clear_error(runs, tmp_path):
    run = tailq.load(runs["aqf"])
    frame = _states(runs["aqf"], 4)
    X = frame[list(run.feature_names)].to_numpy()
    bad = frame.copy()
    bad.loc[bad.index[2], "ttc_inv"] = np.nan
    cases = [
        (lambda: run.quantiles(X[:, :4]), r"X has shape \(4, 4\), not \(N, 5\)"),
        (lambda: run.quantiles(frame.drop(columns="v_lead")), "X has no column 'v_lead'"),
        (lambda: run.quantiles(bad), "X: column ttc_inv, row 2: nan is not a finite number"),
        (lambda: run.quantiles(X, [0.5, 1.0]), r"levels \[1.0\]: must be"),
        (lambda: run.quantiles(X, ["a"]), "must be numbers"),
        (lambda: run.quantiles_at(X, np.array([0.5, 0.5, 0.5])), r"u has shape \(3, 1\)"),
        (lambda: run.quantiles_at(X, 0.0), "strictly inside"),
        (lambda: run.cdf(X, frame[["v_ego"]]), "a has no column 'a_lon'"),
        (lambda: run.sample(X, 0), "must be an integer >= 1"),
        (lambda: run.quantiles(X, given=X[:, :1]), "a 1D run's quantiles are conditional"),
        (lambda: tailq.load(runs["aqf"], variant="evt"), r"no variant 'evt' \(it has gpd,"),
        (lambda: tailq.load(tmp_path), "not a training run"),
        (lambda: tailq.load(runs["qr"]).quantiles(X, [0.3]), r"QR predicts only the levels"),
    ]
    for call, message in cases:
        with pytest.raises(TailqError, match=message):
            call()
    broken = tmp_path / "broken"
    shutil.copytree(runs["dgp"], broken)
    summary = json.loads((broken / "summary.json").read_text())
    del summary["tail"]["dims"]
    (broken / "summary.json").write_text(json.dumps(summary))
    assert tailq.load(broken).variants == ("gpd", "conformal")  # the model as trained loads
    with pytest.raises(TailqError, match='summary.json: "tail" is not GPD tail parameters'):
        tailq.load(broken, variant="gpd")


def test_features_turn_tracks_into_the_runs_inputs(trained):
    from tailq.data.formats import get_format
    from tailq.data.options import SampleFilters

    run = tailq.load(trained)
    manifest = json.loads((Path(run.summary["dataset"]) / "manifest.json").read_text())
    root = Path(manifest["source"]["root"])
    tracks = get_format(manifest["source"]["format"]).read(root, 1, manifest["filters"])
    got = run.features(tracks)
    assert list(got.columns[5:10]) == list(run.feature_names)
    rows = tracks.rows.set_index(["vehicle_id", "frame"]).loc[
        list(zip(got["vehicle_id"], got["frame"], strict=True))
    ]
    np.testing.assert_allclose(got["thw"], rows["dhw"] / rows["v"].clip(lower=0.1))
    np.testing.assert_allclose(
        got["ttc_inv"], (rows["v"] - rows["v_lead"]) / rows["dhw"].clip(lower=0.1)
    )
    # the dataset's filters by default: its stride, not the default one
    stride = int(manifest["filters"]["stride"])
    assert (got["frame"] % stride == 0).all()
    other = SampleFilters(stride=stride * 2)
    assert len(run.features([tracks], other)) < len(got)
    assert run.quantiles(got).shape == (len(got), 9)
    with pytest.raises(TailqError, match="takes a Tracks"):
        run.features(got)


def test_rollout_drives_with_a_runs_variant(trained, tmp_path):
    def fit(model, s, a, names):
        return {
            "tail": fit_tails(model, s, a, 0.01, 0.99, 0.05, 5),
            "calibration": fit_calibration(model, s, a, [0.01, 0.5, 0.99], names),
        }

    run = run_with_variants(trained, tmp_path, fit)
    args = fixed_level_rollout(run, tmp_path, 0.999)
    out = {
        v: last_output(run_cli("rollout", *args, f"rollout.variant={v}", cwd=tmp_path))
        for v in ("null", "gpd")
    }
    metrics = json.loads((out["gpd"] / "metrics.json").read_text())
    assert metrics["model"] == "QR+GPD" and metrics["variant"] == "gpd"
    plain, tail = (pd.read_parquet(out[v] / "trajectories.parquet") for v in out)
    assert set(tail["policy"]) == {"QR+GPD", "log"}
    # the GPD tail's 0.999 quantile, not the QR's, drove: the first actions differ
    first = [t[(t["step"] == 0) & (t["policy"] != "log")]["a"].to_numpy() for t in (plain, tail)]
    assert not np.allclose(*first)
    for bad, message in (
        ("rollout.variant=conformal", "predicts only the levels"),
        ("rollout.variant=evt", "rollout.variant"),
    ):
        proc = run_cli("rollout", *args, "rollout.mode=both", bad, cwd=tmp_path, check=False)
        assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr


def test_import_tailq_stays_cheap_and_loads_the_api_lazily():
    code = (
        "import sys, tailq; assert 'torch' not in sys.modules, 'torch imported';"
        " assert callable(tailq.load) and 'torch' in sys.modules; print(tailq.Run.__name__)"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120
    )
    assert proc.returncode == 0 and proc.stdout.strip() == "Run", proc.stderr


def test_the_example_script_runs(trained, tmp_path):
    proc = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "score_trajectories.py"), str(trained)],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "PIT" in proc.stdout and "a_lon@0.99" in proc.stdout
