"""tailq export: the exported quantile function equals the PyTorch model's (ONNX, TorchScript)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from conftest import last_output, run_cli

from tailq.export import QuantileFunction, export_model, load_exported
from tailq.models import build_model, load_model, save_model
from tailq.models.normalizer import Normalizer
from tailq.models.tails import GPDTail

ort = pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")

METHODS = {  # kind, hyperparameters
    "QR": ("qr", {"hidden": 8, "depth": 1}),
    "QR-noncrossing": ("qr", {"hidden": 8, "depth": 1, "noncrossing": True}),
    "AQF-nlsq": ("aqf", {"hidden": 8, "depth": 1, "n_transforms": 2, "transformer": "nlsq"}),
    "ANF-affine": ("anf", {"hidden": 8, "depth": 1, "n_transforms": 2, "transformer": "affine"}),
    "DGP": ("dgp", {"hidden": 8, "depth": 1}),
    # the tail transform: log_ndtr and ndtri in ONNX operators, out to 1e-5 and 0.99999
    "AQF-nlsq-ttf": (
        "aqf",
        {
            "hidden": 8,
            "depth": 1,
            "n_transforms": 2,
            "transformer": {"name": "nlsq", "tails": "ttf"},
        },
    ),
    "ANF-affine-ttf": (
        "anf",
        {
            "hidden": 8,
            "depth": 1,
            "n_transforms": 2,
            "transformer": {"name": "affine", "tails": "ttf"},
        },
    ),
}


def _model(method: str, d: int, seed: int = 0):
    """A model with random weights and a non-trivial normalisation (F = 5 + 2 (d - 1))."""
    torch.manual_seed(seed)
    kind, hparams = METHODS[method]
    f = 5 + 2 * (d - 1)
    norm = Normalizer(
        torch.linspace(1, 30, f), torch.linspace(0.5, 9, f), [0.1, 0.02][:d], [1.3, 0.4][:d]
    )
    return build_model(kind, f, d, norm, **hparams).eval()


def _states(n: int, f: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.uniform(1, 60, (n, f)) * np.linspace(0.2, 1, f)).astype(np.float32)


def _expected(model, s: np.ndarray, levels: list[float]) -> np.ndarray:
    """The model's own quantiles one level at a time, dim 1 given dim 0's at the same level."""
    s_t, out = torch.from_numpy(s), []
    with torch.no_grad():
        for alpha in levels:
            if model.n_actions == 1:
                out.append(model.quantiles(s_t, [alpha]).numpy()[:, 0])
                continue
            lon = model.quantiles(s_t, [alpha], a_cond=torch.zeros(len(s_t), 2))[:, 0, 0]
            cond = torch.stack([lon, torch.zeros_like(lon)], -1)
            lat = model.quantiles(s_t, [alpha], a_cond=cond)[:, 0, 1]
            out.append(torch.stack([lon, lat], -1).numpy())
    return np.stack(out, 1)  # (N, L, D)


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
@pytest.mark.parametrize("d", [1, 2])
@pytest.mark.parametrize("method", list(METHODS))
def test_exported_quantiles_equal_the_model(method, d, fmt):
    if d == 2 and method.endswith("-ttf"):
        # the lateral reads the longitudinal quantile, which the graph and the reference round an
        # ulp apart; these random heavy tails amplify that to 3e-4 (a trained 2D ttf run exports
        # within 1e-5: test_ttf.py)
        pytest.skip("random-weight heavy tails in 2D: see test_ttf.py")
    model = _model(method, d)
    levels = model.fixed_levels or [1e-5, 0.001, 0.3, 0.5, 0.97, 0.99999]
    levels = np.float32(levels).astype(np.float64).tolist()  # as the float32 input holds them
    s = _states(257, model.n_features)  # not the tracing example's shapes
    got = load_exported(fmt, export_model(model, fmt, model.n_features))(s, np.float32(levels))
    want = _expected(model, s, levels)
    assert got.shape == (257, len(levels), d)
    assert np.ptp(want, axis=1).min() > 1e-3  # m/s^2: it varies with the level
    # A heavy tail multiplies float32 rounding in its input by 1 + λ|y|ψ'(|y|): these random
    # weights put the 1e-5 quantiles at up to 1e29 m/s^2, where the graph's other order of
    # operations rounds to 3e-5 apart. A trained run is held to 1e-5 (test_ttf.py, tailq export).
    rtol = 1e-4 if method.endswith("-ttf") else 1e-5
    np.testing.assert_allclose(got, want, rtol=rtol, atol=1e-5)


def test_qr_gives_nan_at_levels_it_was_not_trained_for():
    model = _model("QR", 1)
    s = _states(4, 5)
    got = load_exported("onnx", export_model(model, "onnx", 5))(s, np.float32([0.5, 0.6, 0.95]))
    assert np.isnan(got[:, 1]).all() and not np.isnan(got[:, [0, 2]]).any()


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_gpd_tail_is_exported(fmt):
    base = _model("QR-noncrossing", 1)
    params = {
        "kind": "gpd",
        "lower": 0.05,
        "inner": 0.25,
        "upper": 0.95,
        "dims": [
            {
                "lower": {"xi": 0.2, "beta": 0.8, "rate": 0.08},  # thresholds off nominal: the
                "upper": {"xi": 2e-4, "beta": 1.3, "rate": 0.03},
            }
        ],
    }  # tails extrapolate from rates
    model = GPDTail(base, params).eval()
    levels = np.float32([1e-5, 0.001, 0.01, 0.5, 0.95, 0.99, 0.99999])
    s = _states(64, 5)
    got = load_exported(fmt, export_model(model, fmt, 5))(s, levels)
    want = model.quantiles(torch.from_numpy(s), levels.astype(np.float64).tolist()).numpy()
    with torch.no_grad():  # the tails reach beyond the base's outer levels
        beyond = model.quantiles(torch.from_numpy(s), [1e-5, 0.99999]).numpy()
        outer = base.quantiles(torch.from_numpy(s), [0.001, 0.999]).numpy()
    assert np.abs(beyond - outer).min() > 1e-3  # the tails replace the base beyond 0.05, 0.95
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_levels_are_an_input_not_a_constant():
    model = _model("AQF-nlsq", 1)
    fn = load_exported("onnx", export_model(model, "onnx", 5))
    s = _states(3, 5)
    a, b = fn(s, np.float32([0.1])), fn(s, np.float32([0.9]))
    assert (b > a).all()
    assert isinstance(
        QuantileFunction(model)(torch.from_numpy(s), torch.tensor([0.5])), torch.Tensor
    )


def test_cli_export_writes_a_new_verified_directory(trained, tmp_path):
    outs = [
        last_output(run_cli("export", f"run={trained}", f"paths.root={tmp_path}", cwd=tmp_path))
        for _ in range(2)
    ]
    assert outs[0] != outs[1]  # never overwritten
    side = json.loads((outs[0] / "model.json").read_text())
    assert side["inputs"]["states"]["features"][0] == {
        "name": "dhw",
        "unit": "m",
        "definition": side["inputs"]["states"]["features"][0]["definition"],
    }
    assert [f["name"] for f in side["inputs"]["states"]["features"]] == [
        "dhw",
        "thw",
        "ttc_inv",
        "v_ego",
        "v_lead",
    ]
    summary = json.loads((trained / "summary.json").read_text())
    assert side["fingerprint"] == summary["fingerprint"] and side["levels"] == summary["levels"]
    assert side["verification"]["max_error"] <= 1e-5
    # the file alone, in onnxruntime, against the checkpoint on test-split states
    from tailq.data.dataset import load_prepared

    s = load_prepared(summary["dataset"]).arrays("test")[0][:500].astype(np.float32)
    session = ort.InferenceSession(str(outs[0] / "quantiles.onnx"))
    got = session.run(None, {"states": s, "levels": np.float32([0.05, 0.5, 0.95])})[0]
    model = load_model(trained / "model.pt")
    want = model.quantiles(torch.from_numpy(s), [0.05, 0.5, 0.95]).detach().numpy()
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_cli_refuses_a_model_onnx_cannot_hold(trained, tmp_path):
    """The spline transformer's bin lookup traces with fixed shapes: one line, exit 2."""
    run = tmp_path / "spline-run"
    shutil.copytree(trained, run, ignore=shutil.ignore_patterns("*.pt"))
    old = load_model(trained / "model.pt")
    spline = build_model(
        "anf", 5, 1, old.norm, hidden=8, depth=1, n_transforms=1, transformer="spline"
    )
    save_model(spline, run / "model.pt")
    summary = json.loads((run / "summary.json").read_text())
    (run / "summary.json").write_text(json.dumps({**summary, "name": "ANF-spline"}))
    done = run_cli(
        "export", f"run={run}", f"paths.root={tmp_path / 'out'}", cwd=tmp_path, check=False
    )
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        "error: ANF-spline (its spline transformer) cannot be exported as onnx"
    )
    assert not list((tmp_path / "out").rglob("quantiles.onnx"))


@pytest.mark.parametrize(
    "override, key",
    [("format=tflite", "format"), ("variant=best", "variant"), ("tolerance=0", "tolerance")],
)
def test_cli_bad_settings_are_one_line(tmp_path, override, key):
    done = run_cli("export", "run=r", override, f"paths.root={tmp_path}", cwd=tmp_path, check=False)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1 and key in lines[0]


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
@pytest.mark.parametrize(("d", "own"), [(1, None), (2, None), (1, "lower")])
def test_conditional_gpd_tail_is_exported(fmt, d, own):
    from tailq.models.conditional_tail import ConditionalGPDTail
    from tailq.models.tail_net import TailNet

    base = _model("AQF-nlsq", d)
    f = 5 + 2 * (d - 1)
    torch.manual_seed(3)
    sides = {}
    for side, (xi, beta, rate) in (("lower", (0.2, 0.8, 0.08)), ("upper", (0.05, 1.3, 0.03))):
        net = TailNet(f + 1, "state", "state")
        torch.nn.init.normal_(net.net[-1].weight, std=0.3)  # a shape and scale that vary
        net.mean.copy_(torch.linspace(1, 30, f + 1))
        net.std.copy_(torch.linspace(0.5, 9, f + 1))
        net.start_at(xi, beta)
        sides[side] = {"xi": xi, "beta": beta, "rate": rate, "net": net.to_json()}
    params = {"kind": "gpd", "lower": 0.05, "inner": 0.25, "upper": 0.95, "dims": [sides] * d}
    if own is not None:  # one side left to the base's own tail: the export reads the base there
        params["tails"] = {"lower": "gpd", "upper": "gpd", own: "base"}
    model = ConditionalGPDTail(base, params).eval()
    s = _states(64, f)
    xi = model.tail_params(torch.from_numpy(s))[(0, "upper")][2]
    assert float(xi.std()) > 0.01  # the shape is a state's
    levels = np.float32([1e-5, 0.001, 0.01, 0.5, 0.95, 0.99, 0.99999])
    got = load_exported(fmt, export_model(model, fmt, f))(s, levels)
    want = _expected(model, s, levels.astype(np.float64).tolist())
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    if own is not None:  # there, exactly the base's quantiles
        np.testing.assert_allclose(got[:, :1], _expected(base, s, [1e-5]), rtol=1e-5, atol=1e-5)
