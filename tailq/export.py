"""``tailq export``: a run's quantile function, normalisation inside, as ONNX or TorchScript."""

from __future__ import annotations

import io
import math
import warnings
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torch import Tensor, nn

from tailq.data.features import ACTION_UNITS, DHW_MIN, FEATURE_UNITS, V_EGO_MIN
from tailq.errors import TailqError
from tailq.highway import _load_run  # the one seam to the run's model, shared with it
from tailq.models.base import LEVEL_TOL
from tailq.models.bounds import Bounded, unbounded
from tailq.models.tails import GPDTail, excess_share, gpd_quantile
from tailq.runs import (
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    discard_on_failure,
    json_safe,
    new_run_dir,
    provenance,
)

__all__ = [
    "FORMATS",
    "FEATURE_DEFINITIONS",
    "QuantileFunction",
    "export_model",
    "load_exported",
    "reference_quantiles",
    "run",
]

FORMATS = {"onnx": "quantiles.onnx", "torchscript": "quantiles.pt"}
OPSET = 17  # ONNX opset: onnxruntime >= 1.12 runs it
FEATURE_DEFINITIONS = {
    "dhw": "distance headway in the dataset's dhw_definition: front_to_rear is the net gap"
    " (leader rear minus follower front), front_to_front adds the leader's length",
    "thw": f"time headway, dhw / max(v_ego, {V_EGO_MIN})",
    "ttc_inv": f"inverse time to collision, (v_ego - v_lead) / max(dhw, {DHW_MIN})",
    "v_ego": "follower speed, positive in the direction of travel",
    "v_lead": "leader speed, positive in the direction of travel",
    "lanes_left": "lanes to the left of the follower's, in the direction of travel",
    "lanes_right": "lanes to the right of the follower's, in the direction of travel",
}


class QuantileFunction(nn.Module):
    """``(states (N, F), levels (L,)) -> quantiles (N, L, D)`` in m/s^2 of a fitted model, in
    operations that trace: what is exported.

    Dim j > 0 at level α is conditional on the earlier dims at their own α-quantile (a 2D run's
    lateral quantile given the longitudinal action at the same level). A model that predicts
    only its trained levels (QR) gives NaN at any other level; a GPD tail gives every level
    beyond its thresholds.
    """

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        bounded = model if isinstance(model, Bounded) else None
        model = unbounded(model)
        self.bounds = bounded  # caps the quantiles at the run's physical limits
        self.tail = model if isinstance(model, GPDTail) else None
        self.model = model.base if self.tail is not None else model
        self.n_actions = int(self.model.n_actions)
        fixed = self.model.fixed_levels
        self.fixed = None if fixed is None else [float(a) for a in fixed]
        self.register_buffer("trained", torch.tensor(self.fixed or [0.5], dtype=torch.float32))

    def _select(self, q: Tensor, u: Tensor) -> Tensor:
        """Values (R, L) at levels ``u`` (L,) from a fixed-level model's (R, L_trained); NaN at
        levels it was not trained for."""
        match = ((u[:, None] - self.trained[None]).abs() <= LEVEL_TOL).to(q.dtype)  # (L, Lt)
        nan = torch.where(match.sum(-1) > 0, 0.0, math.nan).to(q.dtype)  # (L,)
        return q @ match.T + nan

    def _dim(self, j: int, s: Tensor, u: Tensor, a_cond: Tensor | None, rowwise: bool) -> Tensor:
        """Action dim j's base quantiles: (N, L) at levels ``u`` (L,), or (R,) at each row's
        level ``u`` (R,) when ``rowwise``."""
        if self.fixed is not None:
            q = self.model.quantiles(s, self.fixed, a_cond=a_cond)[..., j]  # (R, Lt)
            if not rowwise:
                return self._select(q, u)
            match = ((u[:, None] - self.trained[None]).abs() <= LEVEL_TOL).to(q.dtype)
            return (q * match).sum(-1) + torch.where(match.sum(-1) > 0, 0.0, math.nan)
        if rowwise:
            levels = u[:, None].expand(-1, self.n_actions)  # (R, D)
            return self.model.quantiles_at(s, levels, a_cond=a_cond)[:, j]
        return self.model.quantiles(s, u, a_cond=a_cond)[..., j]

    def _with_tail(
        self, j: int, s: Tensor, u: Tensor, a_cond: Tensor | None, rowwise: bool
    ) -> Tensor:
        body = self._dim(j, s, u, a_cond, rowwise)
        if self.tail is None:
            return body
        t = self.tail
        q = self.model.quantiles(s, t.anchors, a_cond=a_cond)  # (R, 4, D)
        (t_lo, sig_lo, xi_lo, r_lo), (t_hi, sig_hi, xi_hi, r_hi) = (
            tuple(v.double() if isinstance(v, Tensor) else v for v in side)
            for side in t.sides(j, s, q)
        )  # as GPDTail: float32 would lose 1e-5 far out
        u = u.double()
        if not rowwise:  # (N, 1) against levels (L,)
            t_lo, sig_lo, t_hi, sig_hi = (x[:, None] for x in (t_lo, sig_lo, t_hi, sig_hi))
            xi_lo, xi_hi = (x[:, None] if isinstance(x, Tensor) else x for x in (xi_lo, xi_hi))
        # GPDTail's tails, vectorised over levels (a crossing base gets a flat tail)
        above = t_hi + gpd_quantile(excess_share(1 - u, 1 - t.upper, r_hi), xi_hi, sig_hi)
        below = t_lo - gpd_quantile(excess_share(u, t.lower, r_lo), xi_lo, sig_lo)
        tail = torch.where(u > t.cut_upper, above, below).to(body.dtype)
        return torch.where((u > t.cut_upper) | (u < t.cut_lower), tail, body)

    def forward(self, states: Tensor, levels: Tensor) -> Tensor:
        n, d = states.shape[0], self.n_actions
        cond = states.new_zeros(n, d) if d > 1 else None
        first = self._with_tail(0, states, levels, cond, rowwise=False)  # (N, L)
        if self.bounds is not None:
            first = self.bounds.clamp(first[..., None])[..., 0]
        if d == 1:
            return first[..., None]
        # later dims: one row per (state, level), conditional on the earlier dims at that level
        s_rows = states.repeat_interleave(levels.shape[0], dim=0)  # (N L, F)
        u_rows = levels.repeat(n)  # (N L,)
        out = [first.reshape(-1)]
        for j in range(1, d):
            a_cond = torch.stack([*out, *[u_rows * 0] * (d - j)], -1)  # (N L, D)
            out.append(self._with_tail(j, s_rows, u_rows, a_cond, rowwise=True))
        q = torch.stack(out, -1)
        return (q if self.bounds is None else self.bounds.clamp(q)).reshape(n, -1, d)


def _ndtri_symbolic(g, p):
    """Φ⁻¹ in ONNX operators (ONNX has none): Acklam's rational approximation in float64,
    relative error below 1.2e-9, far below float32's resolution."""

    def const(x: float):
        return g.op("Constant", value_t=torch.tensor(x, dtype=torch.float64))

    def poly(x, coeffs):
        acc = const(coeffs[0])
        for c in coeffs[1:]:
            acc = g.op("Add", g.op("Mul", acc, x), const(c))
        return acc

    a = (
        -3.969683028665376e01,
        2.209460984245205e02,
        -2.759285104469687e02,
        1.383577518672690e02,
        -3.066479806614716e01,
        2.506628277459239e00,
    )
    b = (
        -5.447609879822406e01,
        1.615858368580409e02,
        -1.556989798598866e02,
        6.680131188771972e01,
        -1.328068155288572e01,
        1.0,
    )
    c = (
        -7.784894002430293e-03,
        -3.223964580411365e-01,
        -2.400758277161838e00,
        -2.549732539343734e00,
        4.374664141464968e00,
        2.938163982698783e00,
    )
    d = (
        7.784695709041462e-03,
        3.224671290700398e-01,
        2.445134137142996e00,
        3.754408661907416e00,
        1.0,
    )
    p = g.op("Cast", p, to_i=11)  # DOUBLE
    q = g.op("Sub", p, const(0.5))
    r = g.op("Mul", q, q)
    centre = g.op("Div", g.op("Mul", poly(r, a), q), poly(r, b))
    tail_p = g.op("Min", p, g.op("Sub", const(1.0), p))  # the nearer tail's probability
    t = g.op("Sqrt", g.op("Mul", const(-2.0), g.op("Log", tail_p)))
    tail = g.op("Div", poly(t, c), poly(t, d))  # the lower tail's (negative) value
    tail = g.op("Where", g.op("Less", p, const(0.5)), tail, g.op("Neg", tail))
    central = g.op("Less", g.op("Abs", q), const(0.5 - 0.02425))
    return g.op("Cast", g.op("Where", central, centre, tail), to_i=1)  # FLOAT


def _log_ndtr_symbolic(g, x):
    """log Φ in ONNX operators (which have none, and onnxruntime has no float64 Erf), in float64:
    with t = |x| and Q = Φ(-t), Q from the Maclaurin series of erf (37 terms) for t <= 3, and
    log Q = log φ(t) - log(Laplace's continued fraction of the Mills ratio, 40 terms) beyond
    (errors below 1e-13); log Φ(x) is log Q for x < 0 and log(1 - Q) above. The tail transform
    needs log Φ(-t) to 1e-7 out to t = 37."""

    def const(v: float):
        return g.op("Constant", value_t=torch.tensor(v, dtype=torch.float64))

    x64 = g.op("Cast", x, to_i=11)  # DOUBLE
    t = g.op("Abs", x64)
    # near: erf(t/√2) as a series, on t clipped to 3 so that the unselected values stay finite
    w = g.op("Mul", g.op("Min", t, const(3.0)), const(math.sqrt(0.5)))
    minus_w2 = g.op("Neg", g.op("Mul", w, w))
    term, total = w, w
    for n in range(1, 37):
        term = g.op("Div", g.op("Mul", term, minus_w2), const(float(n)))
        total = g.op("Add", total, g.op("Div", term, const(2.0 * n + 1)))
    near_q = g.op(
        "Mul",
        const(0.5),
        g.op("Sub", const(1.0), g.op("Mul", total, const(2 / math.sqrt(math.pi)))),
    )
    # far: on t raised to 3, where the fraction converges
    u = g.op("Max", t, const(3.0))
    fraction = u
    for k in range(40, 0, -1):
        fraction = g.op("Add", u, g.op("Div", const(float(k)), fraction))
    far_log_q = g.op(
        "Sub",
        g.op(
            "Sub", g.op("Mul", const(-0.5), g.op("Mul", u, u)), const(0.5 * math.log(2 * math.pi))
        ),
        g.op("Log", fraction),
    )
    far = g.op("Greater", t, const(3.0))
    log_q = g.op("Where", far, far_log_q, g.op("Log", near_q))
    q = g.op("Where", far, g.op("Exp", far_log_q), near_q)
    upper = g.op("Log", g.op("Sub", const(1.0), q))
    out = g.op("Where", g.op("Less", x64, const(0.0)), log_q, upper)
    return g.op("CastLike", out, x)


def _expm1_symbolic(g, x):
    """expm1 in ONNX operators (which have none) as e^x - 1: the GPD tails, its only user
    here, are computed in float64, where that loses nothing at float32 resolution."""
    return g.op(
        "Sub", g.op("Exp", x), g.op("CastLike", g.op("Constant", value_t=torch.tensor(1.0)), x)
    )


def export_model(model: nn.Module, fmt: str, n_features: int) -> bytes:
    """The serialised :class:`QuantileFunction` of ``model`` (float32, on the CPU)."""
    fn = QuantileFunction(model).float().eval()
    example = (torch.zeros(3, n_features), torch.tensor([0.25, 0.5, 0.75]))
    buffer = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer warnings on shape checks
        if fmt == "torchscript":
            torch.jit.save(torch.jit.trace(fn, example, check_trace=False), buffer)
        else:
            for op, symbolic in (
                ("special_ndtri", _ndtri_symbolic),
                ("expm1", _expm1_symbolic),
                ("special_log_ndtr", _log_ndtr_symbolic),
            ):
                torch.onnx.register_custom_op_symbolic(f"aten::{op}", symbolic, OPSET)
            torch.onnx.export(
                fn,
                example,
                buffer,
                dynamo=False,
                opset_version=OPSET,
                input_names=["states", "levels"],
                output_names=["quantiles"],
                dynamic_axes={
                    "states": {0: "N"},
                    "levels": {0: "L"},
                    "quantiles": {0: "N", 1: "L"},
                },
            )
    return buffer.getvalue()


def load_exported(fmt: str, blob: bytes, threads: int = 0):
    """A function ``(states, levels) -> quantiles`` (float32 numpy) of an exported file's
    bytes, in onnxruntime or torch.jit (``threads``: onnxruntime's intra-op threads, 0 = its
    default)."""
    if fmt == "torchscript":
        loaded = torch.jit.load(io.BytesIO(blob))

        @torch.no_grad()
        def call(s: np.ndarray, u: np.ndarray) -> np.ndarray:
            return loaded(torch.from_numpy(s), torch.from_numpy(u)).numpy()

        return call
    try:
        import onnxruntime as ort
    except ImportError:
        raise TailqError(
            "format=onnx needs onnx and onnxruntime: pip install 'tailq[export]'"
        ) from None
    from onnxruntime.capi.onnxruntime_pybind11_state import Fail

    quiet = ort.SessionOptions()
    quiet.log_severity_level = 4  # a failure is reported once, as one line, by the caller
    quiet.intra_op_num_threads = int(threads)
    session = ort.InferenceSession(blob, quiet, providers=["CPUExecutionProvider"])
    run_quiet = ort.RunOptions()
    run_quiet.log_severity_level = 4

    def call(s: np.ndarray, u: np.ndarray) -> np.ndarray:
        try:
            return session.run(["quantiles"], {"states": s, "levels": u}, run_quiet)[0]
        except Fail as err:
            raise RuntimeError(str(err).removeprefix("[ONNXRuntimeError] : 1 : FAIL : ")) from None

    return call


@torch.no_grad()
def reference_quantiles(model: nn.Module, s: Tensor, levels: list[float]) -> Tensor:
    """What the exported function computes, from the model's own ``quantiles`` one level at a
    time (dim j > 0 given the earlier dims at the same level): (N, L, D)."""
    d, out = model.n_actions, []
    for alpha in levels:
        cond = s.new_zeros(len(s), d)
        for j in range(d):
            cond[:, j] = model.quantiles(s, [alpha], a_cond=cond if d > 1 else None)[:, 0, j]
        out.append(cond.clone())
    return torch.stack(out, 1)


def _exportable(model: nn.Module, name: str) -> None:
    from tailq.models.conformal import Conformal

    if isinstance(unbounded(model), Conformal):
        raise TailqError(
            f"{name}: a conformal calibration cannot be exported (its shifts are"
            " looked up per calibrated level and feature bin outside the graph);"
            " export the run without variant=conformal"
        )


def run(cfg: DictConfig) -> Path:
    """Export ``cfg.run``'s quantile function; returns the new export directory."""
    run_dir, fmt = Path(str(cfg.run)), str(cfg.format)
    variant = None if cfg.variant is None else str(cfg.variant)
    model, summary, prepared = _load_run(run_dir, variant)
    name = str(summary.get("name") or model.kind.upper())
    _exportable(model, name)
    features, actions = prepared.feature_names, prepared.action_names
    model = model.float()
    blob = export_model(model, fmt, len(features))

    s, _ = prepared.arrays("test")
    s = torch.tensor(s[: int(cfg.verify_rows)], dtype=torch.float32)  # (N, F)
    trained = model.fixed_levels
    # the levels as the float32 input holds them, for the reference too
    levels = np.float32(list(cfg.levels or summary["levels"])).astype(np.float64).tolist()
    try:
        got = load_exported(fmt, blob)(s.numpy(), np.asarray(levels, dtype=np.float32))
    except (RuntimeError, ValueError) as err:  # onnxruntime's and torch.jit's failures
        why = str(err).strip().splitlines()[0].split(" Status Message:")[0][:160]
        coupling = (
            f" (its {model.coupling} transformer)" if getattr(model, "coupling", None) else ""
        )
        raise TailqError(
            f"{name}{coupling} cannot be exported as {fmt}: the traced graph fails"
            f" on {len(s)} states and {len(levels)} levels, shapes fixed at"
            f" tracing: {why}"
        ) from None
    want = reference_quantiles(model, s, levels).numpy()
    # float32 resolution: absolute below 1 m/s^2, relative above (GPD tails reach far)
    scaled = np.abs(got - want) / np.maximum(1.0, np.abs(want))
    error = float(np.max(scaled, initial=0.0))
    if not error <= float(cfg.tolerance):
        raise TailqError(
            f"{run_dir}: the exported {name} differs from the PyTorch model by"
            f" {error:.3g} on the test split (tolerance={cfg.tolerance})"
        )

    level_rule = (
        "any level in (0, 1)"
        if trained is None
        else f"the trained levels {trained}; NaN at any other level"
    )
    tail = unbounded(model)
    if isinstance(tail, GPDTail):
        beyond = [
            f"{word} {level:g}"
            for word, level, gpd in (
                ("below", tail.lower, tail.cut_lower > 0),
                ("above", tail.upper, tail.cut_upper < 1),
            )
            if gpd  # a side left to the base's own tail is the base's
        ]
        if beyond:
            level_rule += f", and any level {' or '.join(beyond)} (GPD)"
    sidecar = {
        **provenance(),
        "format": fmt,
        "file": FORMATS[fmt],
        "run": str(run_dir.resolve()),
        "model": name,
        "variant": variant,
        "fingerprint": summary.get("fingerprint"),
        "feature_set": prepared.feature_set,
        "dhw_definition": prepared.manifest["dhw_definition"],
        "inputs": {
            "states": {
                "shape": ["N", len(features)],
                "dtype": "float32",
                "features": [
                    {"name": f, "unit": FEATURE_UNITS[f], "definition": FEATURE_DEFINITIONS[f]}
                    for f in features
                ],
            },
            "levels": {"shape": ["L"], "dtype": "float32", "levels": level_rule},
        },
        "outputs": {
            "quantiles": {
                "shape": ["N", "L", len(actions)],
                "dtype": "float32",
                "actions": [{"name": a, "unit": ACTION_UNITS[a]} for a in actions],
                "bounds": model.bounds if isinstance(model, Bounded) else None,  # capped at, m/s^2
                "conditioning": "dim j > 0 at level alpha given the earlier dims at their own"
                " alpha-quantile"
                if len(actions) > 1
                else None,
            }
        },
        "levels": summary["levels"],
        "verification": {
            "split": "test",
            "rows": len(s),
            "levels": levels,
            "max_error": error,
            "error": "max |exported - torch| / max(1, |torch|), m/s^2",
            "tolerance": float(cfg.tolerance),
            "runtime": "onnxruntime" if fmt == "onnx" else "torch.jit",
        },
    }
    out = new_run_dir(cfg.paths.root, "export", str(cfg.tag or f"{name}-{fmt}"))
    with discard_on_failure(out):
        atomic_write_bytes(out / FORMATS[fmt], blob)
        atomic_write_json(out / "model.json", json_safe(sidecar))
        atomic_write_text(out / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    print(
        f"{name} as {fmt}: {len(features)} features -> {len(actions)} actions, max error"
        f" {error:.2g} on {len(s)} test rows"
    )
    return out
