"""Known-truth generator: highD schema, internal consistency, determinism, oracle calibration."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tailq.data.features import state_features
from tailq.data.synthetic import (
    RECORDING_META_COLUMNS,
    TRACKS_COLUMNS,
    TRACKS_META_COLUMNS,
    generate,
    oracle_cdf_lat,
    oracle_cdf_lon,
    oracle_from_manifest,
    oracle_quantile_lat,
    oracle_quantile_lon,
)

ALPHAS = np.array([0.001, 0.01, 0.05, 0.25, 0.5, 0.75, 0.95, 0.99, 0.999])
DT = 0.04  # s


@pytest.fixture(scope="module")
def out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    generate(root, recordings=2, duration_s=60.0, seed=7)
    return root


def _load(out: Path, rec: int) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    stem = out / f"{rec:02d}_"
    return tuple(pd.read_csv(f"{stem}{k}.csv") for k in (
        "tracks", "tracksMeta", "recordingMeta", "truth"))


def _following(out: Path) -> dict[str, np.ndarray]:
    """Non-override following rows of all recordings, features recomputed from the CSV."""
    parts = []
    for rec in (1, 2):
        t, _, r, truth = _load(out, rec)
        n_up = len(r.upperLaneMarkings[0].split(";")) - 1
        n_lo = len(r.lowerLaneMarkings[0].split(";")) - 1
        d1 = (t.xVelocity < 0).to_numpy()
        sg = np.where(d1, -1.0, 1.0)
        lane = t.laneId.to_numpy()
        left = np.where(d1, n_up + 1 - lane, lane - (n_up + 3))
        right = np.where(d1, lane - 2, n_up + n_lo + 2 - lane)
        keep = (t.precedingId > 0).to_numpy() & (truth.override == 0).to_numpy()
        f = state_features(t.dhw.to_numpy()[keep], (sg * t.xVelocity)[keep],
                           (sg * t.precedingXVelocity)[keep], left[keep], right[keep], "2d")
        parts.append((f, (sg * t.xAcceleration)[keep], (-sg * t.yAcceleration)[keep]))
    return {"f": np.concatenate([p[0] for p in parts]),
            "lon": np.concatenate([p[1] for p in parts]),
            "lat": np.concatenate([p[2] for p in parts])}


def test_files_and_schema(out: Path) -> None:
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted([f"{r:02d}_{k}.csv" for r in (1, 2) for k in (
        "tracks", "tracksMeta", "recordingMeta", "truth")] + ["truth.json"])
    t, m, r, truth = _load(out, 1)
    assert tuple(t.columns) == TRACKS_COLUMNS and len(TRACKS_COLUMNS) == 25
    assert tuple(m.columns) == TRACKS_META_COLUMNS and len(TRACKS_META_COLUMNS) == 16
    assert tuple(r.columns) == RECORDING_META_COLUMNS and len(RECORDING_META_COLUMNS) == 15
    assert list(truth.columns) == ["id", "frame", "override"] and len(truth) == len(t)
    assert (truth[["id", "frame"]].to_numpy() == t[["id", "frame"]].to_numpy()).all()
    assert t.frame.min() == 1 and t.id.min() == 1 and r.frameRate[0] == 25
    assert ((t.x >= 0) & (t.x + t.width <= 420.0 + 1e-6)).all()
    manifest = json.loads((out / "truth.json").read_text())
    assert manifest["generator"] == "tailq.synthetic" and manifest["action_offset"] == 0
    assert manifest["dhw_definition"] == "front_to_rear" and manifest["seed"] == 7
    assert oracle_from_manifest({"oracle": {"generator": manifest["generator"],
                                            "params": manifest["params"]}}) is not None


def test_neighbours_and_headways(out: Path) -> None:
    t = _load(out, 1)[0]
    key = t.set_index(["frame", "id"])
    lead = t[t.precedingId > 0]
    # KeyError unless every leader is present in that frame
    ld = key.loc[list(zip(lead.frame, lead.precedingId, strict=True))]
    assert (ld.laneId.to_numpy() == lead.laneId.to_numpy()).all()
    assert (ld.followingId.to_numpy() == lead.id.to_numpy()).all()  # reciprocal
    d1 = (lead.xVelocity < 0).to_numpy()
    gap = np.where(d1, lead.x - (ld.x.to_numpy() + ld.width.to_numpy()),
                   ld.x.to_numpy() - (lead.x + lead.width))
    np.testing.assert_allclose(lead.dhw, gap, atol=5e-6)
    assert (lead.dhw > 0).all()
    speed = lead.xVelocity.abs()
    np.testing.assert_allclose(lead.thw, lead.dhw / speed, rtol=1e-5, atol=1e-5)
    dv = speed - lead.precedingXVelocity.abs()
    ok = dv.abs() > 0.05  # m/s; below it the 1e-6 rounding of the speeds dominates dhw / dv
    np.testing.assert_allclose(lead.ttc[ok], (lead.dhw / dv)[ok], rtol=1e-3)
    np.testing.assert_allclose(lead.precedingXVelocity, ld.xVelocity.to_numpy(), atol=1e-6)
    free = t[t.precedingId == 0]
    assert (free.dhw == 0).all() and (free.thw == 0).all() and (free.ttc == 0).all()
    d1_all = t.xVelocity < 0
    assert (t.laneId[d1_all] <= t.laneId[~d1_all].min() - 2).all()  # upper lanes, median between


def test_kinematics_and_meta(out: Path) -> None:
    t, m, r, _ = _load(out, 2)
    same = (t.id.diff() == 0).to_numpy()[1:]
    for vel, acc, pos in (("xVelocity", "xAcceleration", "x"), ("yVelocity", "yAcceleration", "y")):
        dv = np.diff(t[vel].to_numpy())[same] / DT
        np.testing.assert_allclose(dv, t[acc].to_numpy()[:-1][same], atol=1e-4)
        dx = np.diff(t[pos].to_numpy())[same]
        v0, a0 = t[vel].to_numpy()[:-1][same], t[acc].to_numpy()[:-1][same]
        np.testing.assert_allclose(dx, v0 * DT + 0.5 * a0 * DT**2, atol=5e-6)
    g = t.groupby("id")
    assert (g.frame.count().to_numpy() == m.numFrames).all()
    assert (g.frame.min().to_numpy() == m.initialFrame).all()
    assert (m.numFrames == m.finalFrame - m.initialFrame + 1).all()
    np.testing.assert_allclose(g.xVelocity.apply(lambda s: s.abs().mean()), m.meanXVelocity,
                               atol=1e-5)
    direction = np.where(g.xVelocity.first() < 0, 1, 2)
    assert (direction == m.drivingDirection).all()
    assert (m.numLaneChanges.to_numpy() == g.laneId.apply(lambda s: (s.diff() != 0).sum() - 1)
            ).all()
    assert r.numVehicles[0] == len(m) == r.numCars[0] + r.numTrucks[0]
    assert abs(r.duration[0] - 60.0) < 1e-9
    assert set(m["class"]) <= {"Car", "Truck"}
    speed = t.xVelocity.abs()
    assert speed.between(10, 50).all()


def test_deterministic(out: Path, tmp_path: Path) -> None:
    generate(tmp_path / "a", recordings=1, duration_s=5.0, seed=7)
    generate(tmp_path / "b", recordings=1, duration_s=5.0, seed=7)
    generate(tmp_path / "c", recordings=1, duration_s=5.0, seed=8)
    for name in ("01_tracks.csv", "01_truth.csv", "truth.json"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    a, c = (tmp_path / d / "01_tracks.csv" for d in ("a", "c"))
    assert a.read_bytes() != c.read_bytes()
    assert not [p for p in (tmp_path / "a").iterdir() if p.name.startswith(".")]


def test_override_fraction_small(out: Path) -> None:
    truth = pd.concat([_load(out, r)[3] for r in (1, 2)])
    assert truth.override.mean() < 0.02


@pytest.mark.parametrize("kind", ["lon", "lat"])
def test_oracle_calibration(out: Path, kind: str) -> None:
    d = _following(out)
    if kind == "lon":
        q = oracle_quantile_lon(d["f"], ALPHAS)
    else:
        q = oracle_quantile_lat(d["f"], d["lon"], ALPHAS)
    n = len(q)
    assert n > 10_000
    cover = (d[kind][:, None] <= q).mean(axis=0)
    tol = 4.0 * np.sqrt(ALPHAS * (1 - ALPHAS) / n) + 2e-4
    assert np.all(np.abs(cover - ALPHAS) < tol), cover


def test_quantile_cdf_consistency(out: Path) -> None:
    d = _following(out)
    f, a_lon = d["f"][:2000], d["lon"][:2000]
    q = oracle_quantile_lon(f, ALPHAS)
    assert (np.diff(q, axis=1) > 0).all()
    np.testing.assert_allclose(oracle_cdf_lon(f, q), np.broadcast_to(ALPHAS, q.shape), atol=1e-8)
    ql = oracle_quantile_lat(f, a_lon, ALPHAS)
    assert (np.diff(ql, axis=1) > 0).all()
    np.testing.assert_allclose(oracle_cdf_lat(f, a_lon, ql), np.broadcast_to(ALPHAS, q.shape),
                               atol=1e-12)


def test_tails_are_not_gaussian(out: Path) -> None:
    d = _following(out)
    q = oracle_quantile_lon(d["f"][:2000], [0.001, 0.5, 0.999])
    sd = d["lon"].std()
    # a Gaussian puts the 0.001 quantile 3.09 sd below the median; the braking mode goes far lower
    assert np.median(q[:, 1] - q[:, 0]) > 3.09 * 0.5 * sd
    assert np.median(q[:, 1] - q[:, 0]) > 2.0 * np.median(q[:, 2] - q[:, 1])


def test_oracle_from_manifest() -> None:
    assert oracle_from_manifest({"oracle": None}) is None
    oracle = oracle_from_manifest({"oracle": {"generator": "tailq.synthetic", "params": {}}})
    s = np.array([[30.0, 1.0, 0.05, 30.0, 28.5, 1.0, 1.0]])
    q = oracle.quantiles(s, ALPHAS, np.array([[0.2, 0.0]]), "2d")
    assert q.shape == (1, 9, 2)
    np.testing.assert_allclose(q[:, :, 0], oracle_quantile_lon(s, ALPHAS))
    np.testing.assert_allclose(q[:, :, 1], oracle_quantile_lat(s, np.array([0.2]), ALPHAS))
    with pytest.raises(ValueError):
        oracle_from_manifest({"oracle": {"generator": "other", "params": {}}})
