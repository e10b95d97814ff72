"""Contract, transform and fit tests of the quantile models."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch

from tailq.errors import TailqError
from tailq.models import (
    ANF,
    AQF,
    MODELS,
    QR,
    Normalizer,
    QuantileModel,
    build_model,
    load_model,
    save_model,
)
from tailq.models.aqf import sample_alphas
from tailq.models.flow import AutoregressiveFlow
from tailq.models.transforms import NLSQ, TRANSFORMERS, Affine
from tailq.models.ttf import TailTransform

torch.set_num_threads(1)  # 4x64 MLPs gain nothing from a second thread, and lose under load

ALPHAS = [0.001, 0.05, 0.25, 0.5, 0.75, 0.95, 0.999]
SMALL = {"hidden": 16, "depth": 2}
SMALL_FLOW = {**SMALL, "n_transforms": 2, "context": 8, "made_hidden": 16}

# (kind, D, hyperparameters): every model x transformer x feature set.
CASES = {
    "qr-1d": ("qr", 1, {**SMALL, "levels": ALPHAS}),
    "qr-noncrossing-1d": ("qr", 1, {**SMALL, "levels": ALPHAS, "noncrossing": True}),
    "qr-2d": ("qr", 2, {**SMALL, "levels": ALPHAS}),
    "qr-noncrossing-2d": ("qr", 2, {**SMALL, "levels": ALPHAS, "noncrossing": True}),
    "dgp-1d": ("dgp", 1, SMALL),
    "dgp-2d": ("dgp", 2, SMALL),
    **{
        f"{kind}-{tr}-{d}d": (kind, d, {**SMALL_FLOW, "transformer": tr})
        for kind in ("anf", "aqf")
        for tr in TRANSFORMERS
        for d in (1, 2)
    },
    "aqf-nlsq-tail-1d": ("aqf", 1, {**SMALL_FLOW, "alpha_sampling": "tail"}),
    "aqf-affine-stratified-2d": (
        "aqf",
        2,
        {**SMALL_FLOW, "transformer": "affine", "alpha_sampling": "stratified"},
    ),
    # a transformer with options, as a run passes its coupling config
    "anf-spline-4bins-2d": (
        "anf",
        2,
        {**SMALL_FLOW, "transformer": {"name": "spline", "bins": 4, "bound": 3.0}},
    ),
    # tail-adaptive flows: the tail transform after the transformers (coupling.tails=ttf)
    **{
        f"{kind}-{tr}-ttf-{d}d": (
            kind,
            d,
            {**SMALL_FLOW, "transformer": {"name": tr, "tails": "ttf"}},
        )
        for kind in ("anf", "aqf")
        for tr in ("nlsq", "spline")
        for d in (1, 2)
    },
}


def n_features(d: int) -> int:
    return 5 if d == 1 else 7


def draw(n: int, d: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """a_lon ~ s0 + (0.5 + 0.5 |s1|) N(0, 1); a_lat | a_lon ~ 0.5 a_lon + 0.3 s2 + 0.3 N(0, 1)."""
    s = torch.randn(n, n_features(d), generator=generator)
    lon = s[:, 0] + (0.5 + 0.5 * s[:, 1].abs()) * torch.randn(n, generator=generator)
    if d == 1:
        return s, lon[:, None]
    lat = 0.5 * lon + 0.3 * s[:, 2] + 0.3 * torch.randn(n, generator=generator)
    return s, torch.stack([lon, lat], dim=-1)


def true_quantiles(s: torch.Tensor, a: torch.Tensor, alphas: torch.Tensor) -> torch.Tensor:
    """The exact conditional quantiles (N, L, D) of :func:`draw`, lateral given a[:, 0]."""
    z = torch.special.ndtri(alphas)
    lon = s[:, :1] + (0.5 + 0.5 * s[:, 1:2].abs()) * z
    if a.shape[1] == 1:
        return lon[..., None]
    lat = 0.5 * a[:, :1] + 0.3 * s[:, 2:3] + 0.3 * z
    return torch.stack([lon, lat], dim=-1)


def make(case: str, seed: int = 0) -> tuple[QuantileModel, torch.Tensor, torch.Tensor]:
    kind, d, hparams = CASES[case]
    torch.manual_seed(seed)
    s, a = draw(2000, d, torch.Generator().manual_seed(seed))
    norm = Normalizer.from_data(s, a)
    return build_model(kind, n_features(d), d, norm, **hparams), s, a


# Contract ------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", list(CASES))
def test_contract(case: str, tmp_path):
    model, s, a = make(case)
    kind, d, _ = CASES[case]
    s, a = s[:64], a[:64]
    assert model.kind == kind and MODELS[kind] is type(model)

    loss = model.loss(s, a)
    assert loss.shape == () and torch.isfinite(loss)
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, f"no gradient reaches {name}"

    q = model.quantiles(s, ALPHAS, a_cond=a)
    assert q.shape == (64, len(ALPHAS), d) and torch.isfinite(q).all()
    x = model.sample(s, 3, generator=torch.Generator().manual_seed(0))
    assert x.shape == (64, 3, d) and torch.isfinite(x).all()

    if not isinstance(model, QR) or model.noncrossing:
        assert (q.diff(dim=1) >= 0).all(), "quantiles must not decrease in alpha"

    some = [6, 0, 3]  # a subset, out of order: the same numbers as with every level
    torch.testing.assert_close(
        model.quantiles(s, [ALPHAS[i] for i in some], a_cond=a), q[:, some], atol=1e-6, rtol=1e-6
    )
    # per-row levels: the trained levels give exactly quantiles(); monotone in u for every model
    # (QR sorts crossed levels before interpolating)
    pick = torch.arange(64) % len(ALPHAS)
    u = torch.tensor(ALPHAS)[pick, None].expand(64, d)
    at = model.quantiles_at(s, u, a_cond=a)
    assert at.shape == (64, d)
    sorted_q = q.sort(dim=1).values if isinstance(model, QR) else q
    torch.testing.assert_close(at, sorted_q[torch.arange(64), pick], atol=1e-5, rtol=1e-5)
    grid = torch.linspace(0.0005, 0.9995, 41)
    rep = model.quantiles_at(
        s[:8].repeat_interleave(41, 0),
        grid.repeat(8)[:, None].expand(-1, d),
        a_cond=a[:8].repeat_interleave(41, 0),
    ).reshape(8, 41, d)
    assert (rep.diff(dim=1) >= -1e-6).all(), "quantiles_at must not decrease in u"

    json.dumps(model.config())
    path = save_model(model, tmp_path / "model.pt")
    assert [p.name for p in tmp_path.iterdir()] == ["model.pt"]  # no temporary file left
    ckpt = torch.load(path, weights_only=True)
    assert set(ckpt) == {"kind", "config", "state_dict", "norm"}
    loaded = load_model(path)
    assert type(loaded) is type(model) and loaded.config() == model.config()
    assert torch.equal(loaded.quantiles(s, ALPHAS, a_cond=a), q)
    again = loaded.sample(s, 3, generator=torch.Generator().manual_seed(0))
    assert torch.equal(again, x)


@pytest.mark.parametrize("case", [c for c in CASES if CASES[c][1] == 2 and "dgp" not in c])
def test_lateral_is_conditional_on_longitudinal(case: str):
    model, s, a = make(case)
    s, a = s[:32], a[:32]
    with pytest.raises(ValueError, match="a_cond"):
        model.quantiles(s, [0.5])
    shifted = a.clone()
    shifted[:, 0] += 1.0
    q, q_shifted = model.quantiles(s, [0.5], a), model.quantiles(s, [0.5], shifted)
    assert torch.equal(q[..., 0], q_shifted[..., 0])  # lon is marginal
    assert not torch.allclose(q[..., 1], q_shifted[..., 1])  # lat reads a_lon
    # A (N, D - 1) prefix is enough.
    assert torch.equal(model.quantiles(s, [0.5], a[:, :1]), q)


@pytest.mark.parametrize("case", [c for c in CASES if CASES[c][0] in ("anf", "aqf")])
def test_flow_depends_on_state(case: str):
    model, s, _ = make(case)
    s = s[:2].clone()
    s[1] = s[0] + 1.0
    q = model.quantiles(s, [0.05, 0.5, 0.95], a_cond=torch.zeros(2, CASES[case][1]))
    assert not torch.allclose(q[0], q[1])


def test_dgp_ignores_a_cond():
    model, s, a = make("dgp-2d")
    assert torch.equal(model.quantiles(s[:8], [0.3]), model.quantiles(s[:8], [0.3], a[:8]))


# QR --------------------------------------------------------------------------------------------


def test_qr_levels_are_independent():
    model, s, a = make("qr-1d")
    model.per_level_loss(s[:64], a[:64])[2].backward()
    for p in model.parameters():
        others = torch.cat([p.grad[:2].flatten(), p.grad[3:].flatten()])
        assert p.grad[2].abs().sum() > 0 and (others == 0).all()


@pytest.mark.parametrize("case", ["qr-1d", "qr-2d"])
def test_qr_inference_in_blocks_gives_the_same_numbers(case: str):
    """Without autograd the stacked MLP goes through its rows in blocks with in-place ReLUs
    (the rollouts' hot path); quantiles_at, quantiles and the networks themselves must give
    exactly what the one pass with autograd gives, at a row count that is no multiple of
    the block."""
    from tailq.models.nets import INFERENCE_ROWS

    model, _, _ = make(case)
    n = 2 * INFERENCE_ROWS + 37
    g = torch.Generator().manual_seed(1)
    s, a = draw(n, model.n_actions, g)
    u = torch.rand(n, model.n_actions, generator=g)
    x = torch.randn(n, n_features(model.n_actions), generator=g)
    with torch.no_grad():
        fast = (model.quantiles_at(s, u, a), model.quantiles(s, ALPHAS, a), model.nets[0](x))
    with torch.enable_grad():
        one = (model.quantiles_at(s, u, a), model.quantiles(s, ALPHAS, a), model.nets[0](x))
    assert one[2].requires_grad  # the one pass ran with autograd
    for f, o in zip(fast, one, strict=True):
        assert torch.equal(f, o.detach())


def test_qr_level_state_round_trip():
    model, s, _ = make("qr-2d")
    kind, d, hparams = CASES["qr-2d"]
    donor = build_model(kind, n_features(d), d, model.norm, **hparams)  # fresh random weights
    before = model.quantiles(s[:16], ALPHAS, s[:16, :2])
    model.load_level_state(3, donor.level_state(3))
    after = model.quantiles(s[:16], ALPHAS, s[:16, :2])
    expected = donor.quantiles(s[:16], ALPHAS, s[:16, :2])
    assert torch.equal(after[:, 3], expected[:, 3])
    keep = [i for i in range(len(ALPHAS)) if i != 3]
    assert torch.equal(after[:, keep], before[:, keep])


def test_qr_rejects_untrained_levels_and_shared_state():
    model, s, _ = make("qr-1d")
    with pytest.raises(ValueError, match="levels it was trained for"):
        model.quantiles(s[:4], [0.5, 0.9])
    assert model.quantiles(s[:4], [0.999, 0.05]).shape == (4, 2, 1)
    noncrossing, _, _ = make("qr-noncrossing-1d")
    with pytest.raises(ValueError, match="noncrossing"):
        noncrossing.level_state(0)


# Transforms and flows --------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(TRANSFORMERS))
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_transform_round_trip_and_log_det(name: str, dtype: torch.dtype):
    transformer = TRANSFORMERS[name]()
    g = torch.Generator().manual_seed(0)
    theta = torch.randn(4096, transformer.n_params, generator=g, dtype=dtype)
    z = 2 * torch.randn(4096, generator=g, dtype=dtype)
    x, ladj = transformer.forward(z, theta)
    z_back, ladj_inv = transformer.inverse(x, theta)
    # Rounding x by one unit moves z by that over f'(z): where the map is flat (a spline's
    # flattest bins have f' < 1e-3 at these random parameters) no inverse does better.
    tol = (1e-5 if dtype == torch.float32 else 1e-10) / ladj.exp().clamp(max=1)
    assert ((z_back - z).abs() <= tol).all()
    # The inverse's log-det is the forward one at the point it returns.
    assert torch.allclose(transformer.forward(z_back, theta)[1], -ladj_inv, atol=1e-4)
    jac = torch.autograd.functional.jacobian(lambda v: transformer.forward(v, theta[:8])[0], z[:8])
    assert torch.allclose(ladj[:8], torch.log(torch.diagonal(jac).abs()), atol=1e-5)


def test_nlsq_extreme_parameters_stay_monotone_and_invertible():
    theta = torch.tensor([[0.0, -8.0, 30.0, 8.0, 0.0], [5.0, 6.0, -30.0, -8.0, 3.0]]).double()
    z = torch.linspace(-20, 20, 20001, dtype=torch.float64)
    x, ladj = NLSQ().forward(z[:, None], theta)
    assert (x.diff(dim=0) > 0).all() and torch.isfinite(ladj).all()
    assert (NLSQ().inverse(x, theta)[0] - z[:, None]).abs().max() < 1e-9


def test_nlsq_inverse_gradient():
    theta = torch.randn(6, 5, dtype=torch.float64, requires_grad=True)
    x = torch.randn(6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, t: NLSQ().inverse(x, t), (x, theta))


@pytest.mark.parametrize("tails", [False, True])
@pytest.mark.parametrize("name", list(TRANSFORMERS))
def test_flow_log_det_is_the_jacobian(name: str, tails: bool):
    flow = AutoregressiveFlow(
        7,
        2,
        TRANSFORMERS[name](),
        n_transforms=3,
        hidden=16,
        depth=2,
        context=8,
        made_hidden=16,
        tail=TailTransform() if tails else None,
    ).double()
    s, x = torch.randn(4, 7, dtype=torch.float64), torch.randn(4, 2, dtype=torch.float64)

    def to_base(x_row: torch.Tensor, s_row: torch.Tensor) -> torch.Tensor:
        x_row = x_row[None]
        return flow.inverse(x_row, flow.params(s_row[None], x_row))[0][0]

    z, ladj = flow.inverse(x, flow.params(s, x))
    for i in range(4):
        jac = torch.autograd.functional.jacobian(lambda v, i=i: to_base(v, s[i]), x[i])
        assert jac[0, 1] == 0  # autoregressive: z_lon ignores x_lat
        assert torch.allclose(torch.linalg.slogdet(jac)[1], ladj[i].sum(), atol=1e-8)
    theta = flow.params(s, x)
    assert torch.allclose(flow.forward(z, theta)[0], x, atol=1e-8)
    assert torch.allclose(flow.generate(s, z), x, atol=1e-8)


def test_affine_identity_at_zero():
    x, ladj = Affine().forward(torch.tensor([1.5]), torch.zeros(1, 2))
    assert torch.allclose(x, torch.tensor([1.5 * (1 + 1e-3)])) and ladj.abs().max() < 1e-3


# AQF alpha sampling ----------------------------------------------------------------------------


@pytest.mark.parametrize("scheme", ["uniform", "stratified", "tail"])
def test_alpha_sampling_is_unbiased(scheme: str):
    alphas, w = sample_alphas((50_000, 8), scheme, generator=torch.Generator().manual_seed(0))
    assert ((alphas > 0) & (alphas < 1)).all()
    for power, exact in [(0, 1.0), (1, 0.5), (2, 1 / 3)]:
        assert (w * alphas**power).mean().item() == pytest.approx(exact, abs=3e-3)
    if scheme == "tail":
        assert (alphas > 0.999).float().mean() > 5 * 0.001


def test_logit_sampling_estimates_the_tail_weighted_integral():
    eps = 1e-3
    alphas, w = sample_alphas(
        (200_000, 4), "logit", generator=torch.Generator().manual_seed(0), tail_eps=eps
    )
    assert alphas.min() >= eps * 0.999 and alphas.max() <= 1 - eps * 0.999 and (w == 1).all()
    z = 2 * math.log((1 - eps) / eps)
    # E[f(alpha)] = int f / (Z alpha (1 - alpha)); with f = alpha (1 - alpha) it is (1 - 2 eps) / Z
    assert (alphas * (1 - alphas)).mean().item() == pytest.approx((1 - 2 * eps) / z, rel=1e-2)
    # every decade of the lower tail gets about as many draws as the next one toward the centre
    decade = lambda lo, hi: ((alphas > lo) & (alphas <= hi)).float().mean().item()  # noqa: E731
    assert decade(1e-3, 1e-2) == pytest.approx(decade(1e-2, 1e-1), rel=0.1)


def test_registry_errors():
    norm = Normalizer([0.0] * 5, [1.0] * 5, [0.0], [1.0])
    with pytest.raises(TailqError, match="unknown model kind"):
        build_model("gan", 5, 1, norm)
    with pytest.raises(TailqError, match="unknown hyperparameters"):
        build_model("dgp", 5, 1, norm, widht=3)
    with pytest.raises(ValueError, match="normalizer"):
        build_model("dgp", 7, 1, norm)
    with pytest.raises(ValueError, match="alpha sampling"):
        AQF(5, 1, norm, alpha_sampling="beta")
    with pytest.raises(TailqError, match="unknown transformer 'cubic'"):
        build_model("anf", 5, 1, norm, transformer="cubic")
    with pytest.raises(TailqError, match=r"unknown options \['bins'\] for transformer 'nlsq'"):
        build_model("aqf", 5, 1, norm, transformer={"name": "nlsq", "bins": 4})


# The plug-in interface: what a trainer and a results table ask of a model -----------------

TINY = {"hidden": 4, "depth": 1}
TINY_FLOW = {**TINY, "n_transforms": 1, "context": 2, "made_hidden": 4}
PAPER_ORDER = ["QR", "DGP", "ANF-affine", "ANF-nlsq", "AQF-affine", "AQF-nlsq"]


def tiny_models() -> list[QuantileModel]:
    """One small model of every method, in no particular order."""
    norm = Normalizer([0.0] * 5, [1.0] * 5, [0.0], [1.0])
    specs = [
        ("aqf", {**TINY_FLOW, "transformer": {"name": "spline", "bins": 3}}),
        ("qr", {**TINY, "levels": ALPHAS, "noncrossing": True}),
        *[
            (kind, {**TINY_FLOW, "transformer": tr})
            for tr in ("nlsq", "affine")
            for kind in ("aqf", "anf")
        ],
        ("dgp", TINY),
        ("anf", {**TINY_FLOW, "transformer": "spline"}),
        ("qr", {**TINY, "levels": ALPHAS}),
    ]
    return [build_model(kind, 5, 1, norm, **hparams) for kind, hparams in specs]


def test_table_rank_puts_the_paper_methods_first_in_the_paper_order():
    models = sorted(tiny_models(), key=lambda m: m.table_rank)
    assert [m.display_name for m in models] == [
        *PAPER_ORDER,
        "QR-noncrossing",
        "ANF-spline",
        "AQF-spline",
    ]
    for m in models:  # summary.json holds it: JSON, and sortable across runs
        assert json.loads(json.dumps(m.table_rank)) == m.table_rank
        assert all(isinstance(x, int) for x in m.table_rank)
    assert len({tuple(m.table_rank) for m in models}) == len(models)


def test_what_a_trainer_asks_of_a_model():
    assert {k for k, cls in MODELS.items() if cls.takes_levels} == {"qr"}
    assert {k for k, cls in MODELS.items() if cls.takes_transformer} == {"anf", "aqf"}
    by_name = {m.display_name: m for m in tiny_models()}
    independent = {name for name, m in by_name.items() if m.independent_levels}
    assert independent == {"QR"}
    assert by_name["QR"].fixed_levels == ALPHAS
    assert {name: m.coupling for name, m in by_name.items() if m.coupling} == {
        "ANF-affine": "affine",
        "ANF-nlsq": "nlsq",
        "AQF-affine": "affine",
        "AQF-nlsq": "nlsq",
        "ANF-spline": "spline",
        "AQF-spline": "spline",
    }
    assert by_name["AQF-spline"].hparams["transformer"] == {
        "name": "spline",
        "bins": 3,
        "bound": 5.0,
        "affine": True,
    }
    for name in ("DGP", "AQF-nlsq"):  # the per-level protocol is QR's alone
        with pytest.raises(NotImplementedError, match="independently"):
            by_name[name].level_state(0)


def test_aqf_takes_the_flow_hyperparameters_without_repeating_them():
    from tailq.config import hparams_schema

    aqf = {f.name: f.default for f in dataclasses.fields(hparams_schema(AQF))}
    flow = {f.name: f.default for f in dataclasses.fields(hparams_schema(ANF))}
    assert aqf == {
        **flow,
        "n_alpha": 16,
        "alpha_sampling": "logit",
        "tail_mix": 0.5,
        "tail_eps": 1e-4,
    }
    assert set(flow) == {
        "n_transforms",
        "hidden",
        "depth",
        "context",
        "made_hidden",
        "made_depth",
    }  # the transformer comes from the coupling group
    norm = Normalizer([0.0] * 5, [1.0] * 5, [0.0], [1.0])
    model = build_model("aqf", 5, 1, norm, **TINY_FLOW, made_depth=2, transformer="affine")
    assert model.hparams["made_depth"] == 2 and model.coupling == "affine"


def test_a_checkpoint_with_a_bare_transformer_name_still_loads(tmp_path):
    model, s, _ = make("anf-nlsq-1d")
    path = save_model(model, tmp_path / "model.pt")
    ckpt = torch.load(path, weights_only=True)
    ckpt["config"]["transformer"] = "nlsq"  # as written before transformers took options
    torch.save(ckpt, path)
    loaded = load_model(path)
    assert loaded.hparams["transformer"] == {"name": "nlsq"}
    assert torch.equal(loaded.quantiles(s[:8], ALPHAS), model.quantiles(s[:8], ALPHAS))


def test_normalizer_from_manifest_and_constant_columns():
    manifest = {
        "features": {"a": {"mean": 1.0, "std": 0.0}, "b": {"mean": 0.0, "std": 2.0}},
        "actions": {"a_lon": {"mean": 0.1, "std": 0.5}},
    }
    norm = Normalizer.from_manifest(manifest, ["b", "a"], ["a_lon"])
    assert norm.feature_mean.tolist() == [0.0, 1.0] and norm.feature_std.tolist() == [2.0, 1.0]
    assert Normalizer.from_dict(norm.to_dict()).to_dict() == norm.to_dict()


# Fits ------------------------------------------------------------------------------------------

FIT_FLOW = {"hidden": 32, "depth": 2, "n_transforms": 2, "context": 16, "made_hidden": 32}
# (kind, D, hyperparameters, steps, learning rate). AQF learns a state-dependent spread more
# slowly than the NLL models (see docs/models.md), so it gets more steps.
FITS = {
    "qr-1d": ("qr", 1, {**SMALL, "levels": [0.05, 0.5, 0.95]}, 400, 1e-2),
    "qr-noncrossing-1d": (
        "qr",
        1,
        {**SMALL, "levels": [0.05, 0.5, 0.95], "noncrossing": True},
        400,
        1e-2,
    ),
    "qr-2d": ("qr", 2, {**SMALL, "levels": [0.05, 0.5, 0.95]}, 400, 1e-2),
    "dgp-1d": ("dgp", 1, SMALL, 400, 1e-2),
    "anf-affine-1d": ("anf", 1, {**SMALL_FLOW, "transformer": "affine"}, 400, 1e-2),
    "anf-nlsq-1d": ("anf", 1, {**SMALL_FLOW, "transformer": "nlsq"}, 400, 1e-2),
    "anf-nlsq-2d": ("anf", 2, {**FIT_FLOW, "transformer": "nlsq"}, 800, 5e-3),
    "aqf-affine-1d": ("aqf", 1, {**FIT_FLOW, "transformer": "affine"}, 1000, 5e-3),
    "aqf-nlsq-1d": (
        "aqf",
        1,
        {**FIT_FLOW, "transformer": "nlsq", "alpha_sampling": "tail"},
        1000,
        5e-3,
    ),
    "aqf-nlsq-2d": (
        "aqf",
        2,
        {**FIT_FLOW, "transformer": "nlsq", "n_alpha": 16, "alpha_sampling": "stratified"},
        1000,
        5e-3,
    ),
    "anf-spline-1d": ("anf", 1, {**SMALL_FLOW, "transformer": "spline"}, 400, 1e-2),
    "aqf-spline-1d": ("aqf", 1, {**FIT_FLOW, "transformer": "spline"}, 1000, 5e-3),
}


@pytest.mark.parametrize("case", list(FITS))
def test_fit_recovers_known_quantiles(case: str):
    kind, d, hparams, steps, lr = FITS[case]
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    norm = Normalizer.from_data(*draw(10_000, d, g))
    model = build_model(kind, n_features(d), d, norm, **hparams)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    schedule = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps)
    for _ in range(steps):
        loss = model.loss(*draw(256, d, g))
        opt.zero_grad()
        loss.backward()
        opt.step()
        schedule.step()
    s, a = draw(1000, d, g)
    alphas = torch.tensor([0.05, 0.5, 0.95])
    with torch.no_grad():
        error = (model.quantiles(s, alphas, a_cond=a) - true_quantiles(s, a, alphas)).abs()
    # The conditional spread ranges over [0.5, ~2]; the marginal quantiles miss by ~0.8.
    assert error.mean(0).max() < 0.2, error.mean(0)
    assert math.isfinite(model.loss(s, a).item())


# Tail fits -------------------------------------------------------------------------------------
# The fits above check 0.05 / 0.5 / 0.95 only, where almost any loss does; the paper's claims are
# about 0.001 and 0.999. Laplace noise has heavier tails than the flows' Gaussian base, so a model
# whose training neglects the tails extrapolates its centre and misses them by > 1 scale unit.

TAIL_LEVELS = (0.001, 0.999)


def laplace_draw(n: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """a ~ s0 + b(s) Laplace(0, 1) with scale b(s) = 0.5 + 0.5 |s1|: a known tail at any level."""
    s = torch.randn(n, 5, generator=generator)
    # Exp(1) - Exp(1) is Laplace(0, 1); -log1p(-u) stays finite for u in [0, 1).
    e = -torch.log1p(-torch.rand(2, n, generator=generator))
    return s, (s[:, 0] + (0.5 + 0.5 * s[:, 1].abs()) * (e[0] - e[1]))[:, None]


def laplace_ppf(alpha: float) -> float:
    return math.log(2 * alpha) if alpha < 0.5 else -math.log(2 * (1 - alpha))


def laplace_cdf(x: torch.Tensor) -> torch.Tensor:
    return torch.where(x < 0, 0.5 * torch.exp(x.clamp(max=0)), 1 - 0.5 * torch.exp(-x.clamp(min=0)))


@pytest.fixture
def one_thread():
    # Reductions split across threads round differently: one thread makes the fit the same on
    # every machine, so its tolerance is judged once.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def fit_tail_model(
    kind: str, hparams: dict, steps: int, lr: float, batch: int, rows: int = 50_000
) -> QuantileModel:
    """Train on a fixed set of ``rows`` Laplace draws (as from a prepared split), in epochs."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    s, a = laplace_draw(rows, g)
    model = build_model(kind, 5, 1, Normalizer.from_data(s, a), **hparams)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    schedule = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps)
    perm, pos = torch.randperm(rows, generator=g), 0
    for _ in range(steps):
        if pos + batch > rows:
            perm, pos = torch.randperm(rows, generator=g), 0
        idx = perm[pos : pos + batch]
        pos += batch
        loss = model.loss(s[idx], a[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
        schedule.step()
    return model.eval()


def tail_errors(model: QuantileModel) -> dict[float, tuple[float, float]]:
    """Per tail level: the mean |error| of the quantile in units of the local scale b(s), and the
    true probability mass below the predicted quantile (exact, from the Laplace CDF)."""
    s = torch.randn(4000, 5, generator=torch.Generator().manual_seed(1)).clamp(-1.5, 1.5)
    b = 0.5 + 0.5 * s[:, 1].abs()
    out = {}
    with torch.no_grad():
        q = model.quantiles(s, list(TAIL_LEVELS))[..., 0]  # (N, 2)
    for i, alpha in enumerate(TAIL_LEVELS):
        z = (q[:, i] - s[:, 0]) / b  # the predicted quantile in noise units
        out[alpha] = ((z - laplace_ppf(alpha)).abs().mean().item(), laplace_cdf(z).mean().item())
    return out


def assert_tails(errors: dict[float, tuple[float, float]], max_error: float) -> None:
    for alpha, (error, mass) in errors.items():
        tail = min(mass, 1 - mass)  # the mass beyond the predicted quantile, ideally 0.001
        assert error < max_error, (alpha, errors)
        assert 0.4e-3 < tail < 2.5e-3, (alpha, errors)


def test_qr_fits_the_tail_levels(one_thread):
    # Independent QR estimates each level directly: its error is sampling noise (~50 draws lie
    # beyond a 0.001 quantile of 50k rows), 0.5-0.9 b over seeds; a level trained at 0.01 misses
    # by 2.3 b and leaves 10x the mass beyond it.
    model = fit_tail_model(
        "qr", {**SMALL, "levels": [0.001, 0.5, 0.999]}, steps=1500, lr=1e-2, batch=4096
    )
    assert_tails(tail_errors(model), max_error=1.2)


def test_aqf_defaults_fit_the_tail_levels(one_thread):
    # The default AQF (nlsq, logit alpha sampling) lands 0.4-0.6 b short of the Laplace tail
    # over seeds (tail mass 1.5-1.8e-3); uniform or stratified sampling lands 1.2-1.5 b short
    # (3.6-4.7e-3): a flow sees the far tail only through the levels its loss samples there.
    model = fit_tail_model(
        "aqf", {**FIT_FLOW, "transformer": "nlsq"}, steps=1500, lr=5e-3, batch=1024
    )
    assert model.hparams["alpha_sampling"] == "logit"  # the default under test
    assert_tails(tail_errors(model), max_error=0.85)
