"""Conditional GPD tails (EQRN): a state-dependent shape and scale beyond an intermediate level."""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from tailq.errors import TailqError
from tailq.models.base import held_out_quantiles, level_index
from tailq.models.tails import (
    AUTO_MARGIN,
    PRIOR_RANGE,
    XI_RANGE,
    GPDTail,
    fit_gpd,
    log_shape_prior,
)

__all__ = [
    "CANDIDATES",
    "STOP_SHARE",
    "TailNet",
    "ConditionalGPDTail",
    "gpd_nll",
    "base_log_density",
    "far_calibration",
    "stop_rows",
    "check_levels",
    "fit_conditional_tails",
    "fit_configured",
    "wrap",
]

# (threshold, inner) levels of the lower tail that tail.shape/scale=state chooses among when
# tail.lower/inner/upper are null, outermost first (the upper tail mirrors them)
CANDIDATES = ((0.001, 0.01), (0.01, 0.05), (0.05, 0.25))
STOP_SHARE = 1 / 3  # of the validation vehicles: early stopping and the threshold criterion
HIDDEN = 16  # units of the tail network's two hidden layers
STEPS, PATIENCE, LR, WEIGHT_DECAY = 400, 20, 2e-2, 1e-4  # full-batch Adam on the exceedances
DENSITY_STEP = 1e-3  # m/s^2: the central difference of a base's cdf that gives its density


class TailNet(nn.Module):
    r"""One tail's GPD parameters at a state: :math:`(\tilde s, \tilde q) \mapsto
    (\sigma(s), \xi(s))`, with :math:`\tilde q` the base's threshold quantile, both
    standardised by the fit rows' ``mean`` / ``std``.

    Raw outputs :math:`r = c + g(\tilde s, \tilde q)` (:math:`g` an MLP, 2 hidden layers of
    :data:`HIDDEN`, its output layer zero at the start so that the net starts at the constant
    fit :math:`c`); a part that is not ``state`` keeps :math:`c` alone. Shape
    :math:`\xi = \xi_0 + (\xi_1 - \xi_0)\,\mathrm{sigmoid}(r_1)` in ``xi_range``
    (``XI_RANGE``; ``PRIOR_RANGE`` for a fit under the shape prior). Scale, with
    the base's local spread :math:`d(s)`: ``scale="state"`` puts the orthogonal parameter
    :math:`\nu = \sigma(1 + \xi) = d(s)\,e^{r_0}` (Pasche & Engelke 2024: the Fisher
    information of :math:`(\nu, \xi)` is diagonal, so the two train without fighting),
    ``"spread"`` keeps :math:`\sigma = d(s)\,e^{c_0}` (today's scale).
    """

    def __init__(
        self,
        n_in: int,
        shape: str,
        scale: str,
        hidden: int = HIDDEN,
        xi_range: Sequence[float] = XI_RANGE,
    ) -> None:
        super().__init__()
        self.shape, self.scale, self.hidden = shape, scale, int(hidden)
        self.xi_range = (float(xi_range[0]), float(xi_range[1]))
        self.register_buffer("mean", torch.zeros(n_in))
        self.register_buffer("std", torch.ones(n_in))
        self.const = nn.Parameter(torch.zeros(2))  # raw (log nu or log beta, xi)
        self.net = nn.Sequential(
            nn.Linear(n_in, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, 2),
        )
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)
        # which raw outputs the network moves: (scale, shape)
        self.register_buffer(
            "mask", torch.tensor([float(scale == "state"), float(shape == "state")])
        )

    def start_at(self, xi: float, beta: float) -> None:
        """Set the constants to a constant GPD(xi, beta d(s)) (the network adds 0 at the start)."""
        lo, hi = self.xi_range
        frac = min(max((xi - lo) / (hi - lo), 1e-4), 1 - 1e-4)
        log_scale = math.log(beta * (1 + xi)) if self.scale == "state" else math.log(beta)
        with torch.no_grad():
            self.const.copy_(torch.tensor([log_scale, math.log(frac / (1 - frac))]))

    def inputs(self, s: Tensor, threshold: Tensor) -> Tensor:
        """The network's standardised inputs (n, F + 1)."""
        x = torch.cat([s, threshold[:, None]], dim=1).to(self.mean.dtype)
        return (x - self.mean) / self.std

    def forward(self, s: Tensor, threshold: Tensor, spread: Tensor) -> tuple[Tensor, Tensor]:
        """Scale (n,) and shape (n,) at states ``s`` (n, F), thresholds (n,), spreads (n,)."""
        return self.from_inputs(self.inputs(s, threshold), spread)

    def from_inputs(self, x: Tensor, spread: Tensor) -> tuple[Tensor, Tensor]:
        """Scale (n,) and shape (n,) from standardised inputs ``x`` (n, F + 1)."""
        raw = self.const + self.mask * self.net(x)  # (n, 2)
        lo, hi = self.xi_range
        xi = lo + (hi - lo) * torch.sigmoid(raw[:, 1])
        factor = torch.exp(raw[:, 0])
        d = spread.clamp_min(0).to(factor.dtype)
        sigma = d * factor / (1 + xi) if self.scale == "state" else d * factor
        return sigma, xi

    def to_json(self) -> dict:
        """The weights as nested lists (JSON: ``summary.json`` holds the whole fit)."""
        return {
            "hidden": self.hidden,
            "shape": self.shape,
            "scale": self.scale,
            "xi_range": list(self.xi_range),
            "state_dict": {
                k: v.detach().double().cpu().tolist() for k, v in self.state_dict().items()
            },
        }

    @classmethod
    def from_json(cls, params: dict) -> TailNet:
        """The net :meth:`to_json` wrote (ValueError on anything else)."""
        try:
            state = {
                k: torch.tensor(v, dtype=torch.float64) for k, v in params["state_dict"].items()
            }
            net = cls(
                len(state["mean"]),
                str(params["shape"]),
                str(params["scale"]),
                int(params["hidden"]),
                params.get("xi_range", XI_RANGE),  # runs before the prior: XI_RANGE
            ).double()
            net.load_state_dict(state)
        except (KeyError, TypeError, ValueError, RuntimeError) as err:
            raise ValueError(f"not a tail network ({type(err).__name__}: {err})") from None
        return net


class ConditionalGPDTail(GPDTail):
    """A :class:`~tailq.models.tails.GPDTail` whose scale and shape are a state's
    (:class:`TailNet` per tail and action dim, from the ``net`` entry of each side)."""

    def __init__(self, base: nn.Module, params: dict) -> None:
        super().__init__(base, params)
        try:
            nets = {
                f"{j}_{side}": TailNet.from_json(dim[side]["net"])
                for j, dim in enumerate(params["dims"])
                for side in ("lower", "upper")
            }
        except (KeyError, TypeError) as err:
            raise ValueError(
                f"not conditional GPD tail parameters ({type(err).__name__}: {err})"
            ) from None
        dtype = next(iter(base.parameters()), torch.empty(0)).dtype
        self.nets = nn.ModuleDict(nets).to(dtype)

    def gpd(
        self, j: int, side: str, s: Tensor, threshold: Tensor, spread: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Dim j's GPD scale (n,) and shape (n,) on ``side`` at states ``s`` (n, F)."""
        net = self.nets[f"{j}_{side}"]
        dtype = net.mean.dtype
        sigma, xi = net(s.to(dtype), threshold.to(dtype), spread.to(dtype))
        return sigma.to(threshold.dtype), xi.to(threshold.dtype)


def gpd_nll(z: Tensor, sigma: Tensor, xi: Tensor) -> Tensor:
    r"""GPD negative log-likelihood (n,) of exceedances ``z`` > 0:
    :math:`\log\sigma + (1 + 1/\xi)\log(1 + \xi z/\sigma)` (:math:`\log\sigma + z/\sigma` at
    :math:`\xi = 0`), :math:`+\infty` outside the support.

    Example:
        >>> gpd_nll(torch.tensor([1.0]), torch.tensor([1.0]), torch.tensor([0.0]))
        tensor([1.])
    """
    small = xi.abs() < 1e-6
    safe = torch.where(small, torch.ones_like(xi), xi)
    t = 1 + safe * z / sigma
    body = torch.where(small, z / sigma, (1 + 1 / safe) * torch.log(t.clamp_min(1e-300)))
    return torch.where(small | (t > 0), torch.log(sigma) + body, torch.full_like(z, math.inf))


def _log_survival(z: Tensor, sigma: Tensor, xi: Tensor) -> Tensor:
    """log P(Z > z) (n,) of a GPD, -inf past a finite endpoint."""
    small = xi.abs() < 1e-6
    safe = torch.where(small, torch.ones_like(xi), xi)
    t = 1 + safe * z / sigma
    return torch.where(
        small,
        -z / sigma,
        torch.where(t > 0, -torch.log(t.clamp_min(1e-300)) / safe, torch.full_like(z, -math.inf)),
    )


@torch.no_grad()
def base_log_density(model: Any, s: Tensor, a: Tensor, j: int) -> Tensor | None:
    r"""A base model's log-density :math:`\log f_j(a_j \mid s, a_{<j})` (n,) of rows ``(s,
    a)``, float64, from a central difference of its :meth:`cdf` over :data:`DENSITY_STEP`
    (in float64: a float32 cdf near 1 cannot resolve an upper tail's density); None for a
    model that has no cdf beyond its trained levels (fixed levels, or none at all)."""
    if model.fixed_levels is not None or not callable(getattr(model, "cdf", None)):
        return None
    m = copy.deepcopy(model).double()
    device = next(iter(m.parameters()), torch.empty(0)).device
    s, a = s.double().to(device), a.double().to(device)
    up, down = a.clone(), a.clone()
    up[:, j] += DENSITY_STEP
    down[:, j] -= DENSITY_STEP
    try:
        mass = m.cdf(s, up)[:, j] - m.cdf(s, down)[:, j]
    except NotImplementedError:
        return None
    return torch.log(mass.double().cpu().clamp_min(1e-300) / (2 * DENSITY_STEP))


def stop_rows(groups: np.ndarray | None, n: int, seed: int) -> Tensor:
    """Which of ``n`` rows (bool (n,)) early-stop the tail fits: the rows of a seeded
    :data:`STOP_SHARE` of the vehicles ``groups`` (n,) (every row its own without them), so
    that no vehicle is in both parts."""
    keys = np.arange(n) if groups is None else np.asarray(groups)
    units, inverse = np.unique(keys, return_inverse=True)
    order = np.random.default_rng(seed).permutation(len(units))
    stop = np.zeros(len(units), dtype=bool)
    stop[order[: max(1, round(len(units) * STOP_SHARE))]] = True
    return torch.from_numpy(stop[inverse.ravel()])


def _train_net(net: TailNet, fit: tuple, stop: tuple, prior: bool) -> dict:
    """Full-batch Adam on the fit part's NLL, keeping the state of the best early-stop NLL
    (the start, the constant fit, included). With ``prior``, the fit part's loss adds
    :func:`~tailq.models.tails.log_shape_prior` of the shapes averaged over its rows, once
    (the generalized MLE of a constant shape, as :func:`fit_gpd` with ``prior``)."""
    fit, stop = (
        (net.inputs(s, t), d.to(net.mean.dtype), z.to(net.mean.dtype)) for s, t, d, z in (fit, stop)
    )  # the inputs once: the steps are the cost

    def mean_nll(part: tuple, penalised: bool = False) -> Tensor:
        x, d, z = part
        sigma, xi = net.from_inputs(x, d)
        value = gpd_nll(z, sigma, xi).mean()
        return value - log_shape_prior(xi).mean() / len(z) if penalised else value

    opt = torch.optim.Adam(net.parameters(), lr=LR, weight_decay=WEIGHT_DECAY)
    with torch.no_grad():
        best = float(mean_nll(stop))
    state, bad, steps = {k: v.clone() for k, v in net.state_dict().items()}, 0, 0
    while steps < STEPS:
        steps += 1
        opt.zero_grad()
        loss = mean_nll(fit, prior)
        if not torch.isfinite(loss):
            break
        loss.backward()
        opt.step()
        with torch.no_grad():
            value = float(mean_nll(stop))
        if value < best - 1e-7:
            best, bad = value, 0
            state = {k: v.clone() for k, v in net.state_dict().items()}
        else:
            bad += 1
            if bad >= PATIENCE:
                break
    net.load_state_dict(state)
    return {"stop_nll": best, "steps": steps}


def _candidates(
    lower: float | None, inner: float | None, upper: float | None, fixed: Sequence[float] | None
) -> list[tuple[float, float, float, float]]:
    """(lower, inner, upper, inner) level quadruples to fit: the given levels, or those of
    :data:`CANDIDATES` the model predicts."""
    if lower is not None:
        return [(float(lower), float(inner), float(upper), float(inner))]
    ok = [
        (lo, inn, 1 - lo, inn)
        for lo, inn in CANDIDATES
        if fixed is None
        or all(level_index(x, fixed) is not None for x in (lo, inn, 1 - inn, 1 - lo))
    ]
    if not ok:
        raise TailqError(
            f"tail=gpd: the model's levels {list(fixed or [])} include none of the"
            f" threshold and inner levels it can choose from ({CANDIDATES}); set"
            " tail.lower/inner/upper to trained levels"
        )
    return ok


@torch.no_grad()
def _fit_side(
    s: Tensor,
    a: Tensor,
    q: Tensor,
    stop: Tensor,
    side: str,
    j: int,
    shape: str,
    scale: str,
    seed: int,
    prior: bool,
) -> dict | None:
    """One tail's fit from anchors ``q`` (N, 2, D): the threshold and the inner level's
    quantile. None where the fit part has fewer than two exceedances."""
    thr, inn = q[:, 0, j], q[:, 1, j]
    over = (thr - a[:, j]) if side == "lower" else (a[:, j] - thr)
    spread = (inn - thr) if side == "lower" else (thr - inn)
    keep = (over > 0) & (spread > 0)  # a crossing base's rows have no scale to fit
    fit, held = keep & ~stop, keep & stop
    if int(fit.sum()) < 2 or int(held.sum()) < 1:
        return None
    xi, beta = fit_gpd((over[fit] / spread[fit]).numpy(), prior)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        # float32 steps: the NLL needs no more
        net = TailNet(s.shape[1] + 1, shape, scale, xi_range=PRIOR_RANGE if prior else XI_RANGE)
    x = torch.cat([s.double(), thr[:, None]], dim=1)[fit]
    net.mean.copy_(x.mean(0))
    net.std.copy_(x.std(0).clamp_min(1e-8))
    net.start_at(xi, beta)
    # the constant alternative is the start itself, never moved: where training kept the
    # start, the two are the same numbers and the state fit cannot win by rounding
    const = copy.deepcopy(net)
    const.shape = "constant"
    const.mask.zero_()
    parts = [(s[m], thr[m], spread[m], over[m]) for m in (fit, held)]
    with torch.enable_grad():
        trained = _train_net(net, *parts, prior)
    net.double()
    const.double()
    return {
        "xi": xi,
        "beta": beta,
        "exceedances": int(keep.sum()),
        "fit_exceedances": int(fit.sum()),
        "stop_exceedances": int(held.sum()),
        "rate": float((over > 0).double().mean()),
        **trained,
        "_nets": {"state": net, "constant": const},
    }


def _deviance(
    fits: list[dict], s: Tensor, a: Tensor, q: Tensor, stop: Tensor, side: str, j: int
) -> list[dict[str, Tensor]] | None:
    """Each candidate's held-out deviances on one tail, per row and parametrisation
    (``{"state": (n,), "constant": (n,)}``): -2 log f(a | s, a beyond the outermost
    candidate's threshold) on the early-stop rows beyond that threshold, the same rows for
    every candidate (q: (N, K, D), the candidates' thresholds then inners); None without such
    rows."""
    sign = -1.0 if side == "lower" else 1.0
    out_thr = q[:, 0, j]  # the outermost candidate's threshold
    rows = stop & (sign * (a[:, j] - out_thr) > 0)
    if not rows.any():
        return None
    values = []
    for k, fit in enumerate(fits):
        thr, inn = q[rows, 2 * k, j], q[rows, 2 * k + 1, j]
        spread = sign * (thr - inn)
        z = sign * (a[rows, j] - thr)
        z_out = (sign * (out_thr[rows] - thr)).clamp_min(0)
        per = {}
        for name, net in fit["_nets"].items():
            sigma, xi = net(s[rows].double(), thr, spread)
            per[name] = 2 * (gpd_nll(z, sigma, xi) + _log_survival(z_out, sigma, xi))
        values.append(per)
    return values


def prefer_state(state: Tensor, constant: Tensor) -> tuple[bool, float, float]:
    r"""The one-standard-error rule between a tail's state-dependent fit and its constant
    one, from their held-out deviances per row (n,) on the same rows: the state's, only
    where its mean gain :math:`\bar g` (:math:`g_i` = constant − state) exceeds the gain's
    standard error :math:`\mathrm{sd}(g)/\sqrt n`. The state net was early-stopped on these
    rows, so its deviance there is optimistic; a gain within the noise backs no more than one
    shape and scale factor (Hastie, Tibshirani & Friedman 2009, sec. 7.10).

    Returns:
        (whether the state fit is kept, the mean gain, its standard error).

    Example:
        >>> prefer_state(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([1.5, 2.5, 3.5]))
        (True, 0.5, 0.0)
    """
    gain = (constant - state).double()
    if not bool(torch.isfinite(gain).all()):  # one outside a fit's support: the finite one
        return bool(torch.isfinite(state).all()), math.nan, math.nan
    mean = float(gain.mean())
    se = float(gain.std() / math.sqrt(len(gain))) if len(gain) > 1 else math.inf
    return mean > se, mean, se


def _censored(fit: dict, s: Tensor, a: Tensor, q: Tensor, out_thr: Tensor, side: str) -> Tensor:
    r"""-2 x the censored log-likelihood (Diks, Panchenko & van Dijk 2011) of each row (n,)
    of one dim under a fitted POT tail (its chosen net) on anchors ``q`` (n, 2): beyond the
    outermost threshold ``out_thr`` (n,), the tail's density :math:`\zeta f(z)`; inside it,
    :math:`1 - \zeta S(z_{out})`, the tail's probability of not getting there."""
    sign = -1.0 if side == "lower" else 1.0
    thr, inn = q[:, 0], q[:, 1]
    spread = (sign * (thr - inn)).clamp_min(1e-12)  # a crossing base: a degenerate tail
    sigma, xi = fit["_nets"][fit["parametrisation"]](s, thr, spread)
    z = sign * (a - thr)
    log_p = math.log(fit["rate"]) + _log_survival((sign * (out_thr - thr)).clamp_min(0), sigma, xi)
    density = math.log(fit["rate"]) - gpd_nll(z, sigma, xi)
    return -2 * torch.where(sign * (a - out_thr) > 0, density, torch.log(-torch.expm1(log_p)))


def far_calibration(a: Tensor, far_q: Tensor, side: str, far: float) -> list[dict]:
    """Per action dim, whether a base's own quantile one decade beyond the outermost
    threshold, ``far_q`` (N, D) at tail probability ``far``, leaves that share of the held-out
    rows ``a`` (N, D) beyond it: the exact binomial (Clopper-Pearson) 95 % interval of the
    share beyond holds ``far`` (the evidence evaluate shows on the test split, here on rows
    the base never trained on).

    Example:
        >>> a = torch.linspace(0, 1, 10_001)[:, None]
        >>> [d["calibrated"] for d in far_calibration(a, torch.full((10_001, 1), 0.001),
        ...                                           "lower", 1e-3)]
        [True]
    """
    from tailq.evaluation.exceedance import clopper_pearson

    sign = -1.0 if side == "lower" else 1.0
    out = []
    for j in range(a.shape[1]):
        k = int((sign * (a[:, j] - far_q[:, j].to(a.dtype)) > 0).sum())
        lo, hi = (float(x) for x in clopper_pearson(k, len(a)))
        out.append({"beyond": k, "rows": len(a), "ci": [lo, hi], "calibrated": lo <= far <= hi})
    return out


def _own_tail(
    model: Any,
    fits: list[dict],
    s: Tensor,
    a: Tensor,
    q: Tensor,
    stop: Tensor,
    side: str,
    level: float,
    far_q: Tensor | None,
) -> dict | None:
    """Whether one side keeps the base's own law beyond the threshold instead of the chosen
    GPD ``fits`` (one per dim; ``q`` (N, K, D): the kept candidates' anchors, the outermost
    first, the chosen one at ``fits[0]["_k"]``): only where (1) the censored likelihood of
    every early-stop row, summed over the dims, is the base's at least as high as the GPD's
    (the lower deviance, as between thresholds: the full benchmark found a one-standard-error
    preference for the base keeping a flow's too light tail on a heavy truth), and (2) the
    base's quantile a decade further out,
    ``far_q`` (N, D), is calibrated on every held-out row (:func:`far_calibration`): a few
    dozen rows beyond the threshold cannot tell a tail that bends off a decade later, the
    share beyond the next decade's quantile can. None for a base without a density beyond
    its trained levels."""
    if far_q is None:
        return None
    rows = torch.nonzero(stop).ravel()
    tail_prob = level if side == "lower" else 1 - level  # the base's, beyond its own quantile
    sign = -1.0 if side == "lower" else 1.0
    base = torch.zeros(len(rows), dtype=torch.float64)
    gpd = torch.zeros(len(rows), dtype=torch.float64)
    for j, fit in enumerate(fits):
        out_thr = q[rows, 0, j]
        beyond = sign * (a[rows, j] - out_thr) > 0
        log_f = base_log_density(model, s[rows[beyond]], a[rows[beyond]], j)
        if log_f is None:
            return None
        base += -2 * math.log1p(-tail_prob)
        base[beyond] = base[beyond] - 2 * (log_f - math.log1p(-tail_prob))
        k = fit["_k"]
        gpd += _censored(fit, s[rows], a[rows, j], q[rows, 2 * k : 2 * k + 2, j], out_thr, side)
    finite, gain, se = prefer_state(gpd, base)  # the gain's mean and standard error
    keep_gpd = finite if math.isnan(gain) else gain > 0
    far = tail_prob / 10
    calibration = far_calibration(a, far_q, side, far)
    calibrated = all(c["calibrated"] for c in calibration)
    return {
        "tail": "gpd" if keep_gpd or not calibrated else "base",
        "gpd_gain": None if math.isnan(gain) else gain,
        "gpd_gain_se": None if math.isnan(se) else se,
        "rows": len(rows),
        "far": {"level": far if side == "lower" else 1 - far, "dims": calibration},
    }


def _choose(
    fits: list[list[dict]], s: Tensor, a: Tensor, q: Tensor, stop: Tensor, side: str
) -> tuple[np.ndarray, list[list[dict]]]:
    """Each candidate's held-out deviance on one tail, summed over the dims (K,), each dim's
    parametrisation chosen by :func:`prefer_state` and written into its fit (``net``,
    ``parametrisation``); and per candidate and dim the record of that choice."""
    dev = np.zeros(len(fits))
    records: list[list[dict]] = [[] for _ in fits]
    for j in range(a.shape[1]):
        per_row = _deviance([f[j] for f in fits], s, a, q, stop, side, j)
        for k, fit in enumerate(f[j] for f in fits):
            if per_row is None:  # no held-out evidence: nothing backs a state fit
                name, gain, se, value = "constant", math.nan, math.nan, math.nan
            else:
                state, gain, se = prefer_state(per_row[k]["state"], per_row[k]["constant"])
                name = "state" if state else "constant"
                value = float(per_row[k][name].mean())
            fit["parametrisation"] = name
            fit["net"] = fit["_nets"][name].to_json()
            dev[k] += value
            records[k].append(
                {
                    "parametrisation": name,
                    "state_gain": None if math.isnan(gain) else gain,
                    "state_gain_se": None if math.isnan(se) else se,
                }
            )
    return dev, records


@torch.no_grad()
def fit_conditional_tails(
    model: Any,
    s: Tensor,
    a: Tensor,
    groups: np.ndarray | None,
    shape: str,
    scale: str,
    lower: float | None,
    inner: float | None,
    upper: float | None,
    min_exceedances: int,
    seed: int = 0,
    batch: int = 65_536,
    prior: bool = True,
    own_tail: bool = True,
) -> dict:
    """Conditional GPD tails of ``model`` fitted on held-out rows ``(s, a)`` it never trained
    on (the validation split), split by vehicle ``groups`` into a fit part and an early-stop
    part (:func:`stop_rows`).

    Per tail side and action dim, the exceedances over the model's threshold quantile train a
    :class:`TailNet` from the constant MLE (:func:`~tailq.models.tails.fit_gpd`). With
    ``lower``/``inner``/``upper`` None, each side's threshold is chosen from
    :data:`CANDIDATES` (those the model predicts and whose fit part holds
    ``AUTO_MARGIN`` x ``min_exceedances`` exceedances in every dim) by the held-out deviance
    of :func:`_deviance`, summed over the dims; ``choice`` records candidates, values and
    the choice. At every threshold, each dim's tail keeps its trained net only where
    :func:`prefer_state` finds it better than the constant MLE it started from on those
    held-out rows; else the constant fit (``parametrisation`` in each side's entry): a state
    net on a few hundred exceedances can fit them a little better and extrapolate worse.
    With ``prior``, every shape is the generalized MLE under
    :func:`~tailq.models.tails.log_shape_prior`. With ``own_tail``, a side keeps the base's own
    law beyond the threshold where the chosen GPD does not beat it (:func:`_own_tail`;
    ``tails`` and ``choice[side]["own_tail"]`` record it).

    Returns:
        The parameters :class:`ConditionalGPDTail` takes (JSON-ready).
    """
    stop = stop_rows(groups, len(s), seed)
    cands = _candidates(lower, inner, upper, model.fixed_levels)
    a64 = a.double().cpu()
    s64 = s.double().cpu()
    sides: dict[str, dict] = {}
    choice: dict[str, dict] = {}
    for side in ("lower", "upper"):
        levels = [(c[0], c[1]) if side == "lower" else (c[2], 1 - c[3]) for c in cands]
        # a decade beyond each threshold: the base's own tail's calibration check
        far = (
            [lv / 10 if side == "lower" else 1 - (1 - lv) / 10 for lv, _ in levels]
            if own_tail and model.fixed_levels is None
            else []
        )
        q = held_out_quantiles(model, s, a, [x for pair in levels for x in pair] + far, batch)
        fits, kept = [], []
        for k, (level, _) in enumerate(levels):
            per_dim = [
                _fit_side(
                    s64, a64, q[:, 2 * k : 2 * k + 2], stop, side, j, shape, scale, seed, prior
                )
                for j in range(a.shape[1])
            ]
            enough = all(
                f is not None
                and f["fit_exceedances"]
                >= (min_exceedances if len(cands) == 1 else AUTO_MARGIN * min_exceedances)
                for f in per_dim
            )
            if enough:
                fits.append(per_dim)
                kept.append(k)
            elif len(cands) == 1:
                n = min((f or {"fit_exceedances": 0})["fit_exceedances"] for f in per_dim)
                raise TailqError(
                    f"tail=gpd: only {n} held-out rows of the fit part lie beyond the model's"
                    f" {level:g} quantile; the fit needs tail.min_exceedances={min_exceedances}"
                    " (more data, or thresholds further inside)"
                )
        if not fits:
            raise TailqError(
                f"tail.min_exceedances={min_exceedances}: the validation split's fit part"
                f" ({len(s) - int(stop.sum()):,} rows) holds fewer than"
                f" {AUTO_MARGIN * min_exceedances} rows beyond every candidate threshold"
                f" {[lv for lv, _ in levels]}; use more data, or set tail.lower/inner/upper"
            )
        cols = [c for k in kept for c in (2 * k, 2 * k + 1)]
        dev, records = _choose(fits, s64, a64, q[:, cols], stop, side)
        best = int(np.nanargmin(dev)) if np.isfinite(dev).any() else len(kept) - 1
        k = kept[best]
        for fit in fits[best]:
            fit["_k"] = best  # its anchors' place in q[:, cols]
        own = (
            _own_tail(
                model,
                fits[best],
                s64,
                a64,
                q[:, cols],
                stop,
                side,
                levels[kept[0]][0],
                q[:, 2 * len(levels) + kept[0]] if far else None,
            )
            if own_tail
            else None
        )
        sides[side] = {
            "level": levels[k][0],
            "inner": cands[k][1 if side == "lower" else 3],
            "dims": fits[best],
            "tail": "gpd" if own is None else own["tail"],
        }
        choice[side] = {
            "criterion": "held-out GPD deviance on the early-stop vehicles' exceedances over"
            " the outermost candidate threshold (lower is better), of each candidate's state"
            " fit where it beats its constant fit there by more than one standard error"
            " (else of the constant fit)",
            "candidates": [
                {
                    "level": levels[kk][0],
                    "deviance": None if math.isnan(d) else d,
                    "fit_exceedances": min(f["fit_exceedances"] for f in fs),
                    "dims": recs,
                }
                for kk, d, fs, recs in zip(kept, dev.tolist(), fits, records, strict=True)
            ],
            "chosen": levels[k][0],
            # the base's own law beyond the threshold against the chosen GPD (None: the base
            # has no density there)
            "own_tail": None
            if own is None
            else {
                "criterion": "censored log-likelihood of every early-stop row beyond the"
                " outermost candidate threshold (Diks et al. 2011), the chosen GPD kept where"
                " it is higher than the base's own law's, or where the base's quantile a"
                " decade further out is off on the held-out rows (its exact 95 % interval)",
                **own,
            },
            "tail": sides[side]["tail"],
        }
    dims = []
    for j in range(a.shape[1]):
        dims.append(
            {
                side: {
                    **{k: v for k, v in sides[side]["dims"][j].items() if not k.startswith("_")},
                    "nominal": (
                        sides[side]["level"] if side == "lower" else 1 - sides[side]["level"]
                    ),
                }
                for side in ("lower", "upper")
            }
        )
    return {
        "kind": "gpd",
        "shape": shape,
        "scale": scale,
        "prior": "geophysical" if prior else "none",
        "lower": sides["lower"]["level"],
        "upper": sides["upper"]["level"],
        "inner": sides["lower"]["inner"],
        "inner_lower": sides["lower"]["inner"],
        "inner_upper": sides["upper"]["inner"],
        "tails": {side: sides[side]["tail"] for side in ("lower", "upper")},
        "choice": choice,
        "split": {
            "stop_share": STOP_SHARE,
            "stop_rows": int(stop.sum()),
            "fit_rows": int((~stop).sum()),
            "by": "row" if groups is None else "vehicle",
        },
        "dims": dims,
    }


def check_levels(
    lower: float | None,
    inner: float | None,
    upper: float | None,
    min_exceedances: int,
    n_rows: int,
    fixed: Sequence[float] | None,
) -> None:
    """Refuse, before training, tail levels that ``n_rows`` validation rows (their fit part)
    cannot support for a conditional tail, or that the model does not predict."""
    n_fit = int(n_rows * (1 - STOP_SHARE))
    cands = _candidates(lower, inner, upper, fixed)
    if lower is not None:
        for key, level in (
            ("tail.lower", lower),
            ("tail.inner", inner),
            ("tail.inner", 1 - inner),
            ("tail.upper", upper),
        ):
            if fixed is not None and level_index(level, fixed) is None:
                raise TailqError(
                    f"{key}={level:g}: not among the model's trained levels"
                    f" {list(fixed)}; set tail.lower/inner/upper to trained levels"
                )
        for key, level, share in (("tail.lower", lower, lower), ("tail.upper", upper, 1 - upper)):
            if n_fit * share < min_exceedances:
                raise TailqError(
                    f"{key}={level:g}: the validation split's fit part ({n_fit:,} of"
                    f" {n_rows:,} rows) holds only about {n_fit * share:.0f} beyond it, and"
                    f" the fit needs tail.min_exceedances={min_exceedances}; move it inside,"
                    " or null tail.lower/inner/upper to choose it from the data"
                )
    elif n_fit * cands[-1][0] < AUTO_MARGIN * min_exceedances:
        raise TailqError(
            f"tail.min_exceedances={min_exceedances}: the validation split's fit part"
            f" ({n_fit:,} of {n_rows:,} rows) holds only about {n_fit * cands[-1][0]:.0f}"
            f" beyond the {cands[-1][0]:g} quantile, the innermost candidate threshold; use"
            " more data, or set tail.lower/inner/upper"
        )


def fit_configured(
    model: Any, s: Tensor, a: Tensor, groups: np.ndarray | None, tail: Any, seed: int
) -> dict:
    """The tail that the ``tail`` config asks for, fitted on held-out rows: today's constant
    GPD (:func:`~tailq.models.tails.fit_tails`) for ``shape=constant, scale=spread``, else a
    conditional one (:func:`fit_conditional_tails`); ``seconds`` records the fit's wall time."""
    from tailq.models.tails import fit_tails

    start = time.perf_counter()
    if (tail.shape, tail.scale) == ("constant", "spread"):
        params = fit_tails(
            model,
            s,
            a,
            lower=float(tail.lower),
            upper=float(tail.upper),
            inner=float(tail.inner),
            min_exceedances=int(tail.min_exceedances),
        )
    else:
        params = fit_conditional_tails(
            model,
            s,
            a,
            groups,
            str(tail.shape),
            str(tail.scale),
            tail.lower,
            tail.inner,
            tail.upper,
            int(tail.min_exceedances),
            seed,
            prior=tail.prior == "geophysical",
            own_tail=tail.own == "compare",
        )
    params["seconds"] = time.perf_counter() - start  # the tail fit's cost beside training
    return params


def wrap(base: nn.Module, params: dict) -> GPDTail:
    """The tailed model of fitted tail parameters: conditional where they hold networks."""
    dims = params.get("dims") if isinstance(params, dict) else None
    conditional = isinstance(dims, list) and any(
        isinstance(d, dict) and isinstance(d.get("lower"), dict) and "net" in d["lower"]
        for d in dims
    )
    return (ConditionalGPDTail if conditional else GPDTail)(base, params)
