"""Generalized Pareto tails beyond a fitted model's threshold quantiles (extreme value theory)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from tailq.errors import TailqError
from tailq.models.base import as_alphas, held_out_quantiles, level_index

__all__ = [
    "PRIOR_RANGE",
    "log_shape_prior",
    "fit_gpd",
    "gpd_quantile",
    "excess_share",
    "beyond_of_share",
    "tail_levels",
    "fit_tails",
    "GPDTail",
]

XI_RANGE = (-0.5, 1.0)  # shapes beyond: no finite variance (xi >= 1) or a poorly posed MLE
# the support of the shape prior (log_shape_prior): Martins & Stedinger's Beta(6, 9) on
# kappa = -xi in [-0.5, 0.5]
PRIOR_RANGE = (-0.5, 0.5)
PRIOR_P, PRIOR_Q = 6, 9
# (threshold, inner) levels tail=gpd chooses from when tail.lower/inner/upper are null, outermost
# first (the upper side mirrors them)
AUTO_LEVELS = ((0.001, 0.01), (0.01, 0.05))
AUTO_MARGIN = 2  # auto: expect this many times tail.min_exceedances beyond each threshold
# Log-survival distance beyond a threshold (one decade) from which the tail is the
# peaks-over-threshold quantile exactly; nearer, it is blended in so as to join the base
JOIN = math.log(10)


def log_shape_prior(xi: Tensor) -> Tensor:
    r"""The log-density of the "geophysical" prior on a GPD shape (Martins & Stedinger 2000,
    2001): :math:`\kappa = -\xi \sim` Beta(6, 9) on [-0.5, 0.5], so :math:`\pi(\xi) \propto
    (0.5 - \xi)^5 (0.5 + \xi)^8` (mean 0.1, sd 0.12), normalised; elementwise, ``-inf`` outside
    ``PRIOR_RANGE``.

    Why: with a hundred exceedances the shape's MLE has a standard error near 0.1-0.2 and is
    skewed towards too heavy tails, which a quantile 1e3 beyond the threshold's level turns
    into metres per second squared; the prior keeps the shape where physical tails lie and
    weighs as one observation of it against the data's (the generalized MLE).

    Example:
        >>> round(float(log_shape_prior(torch.tensor(0.1, dtype=torch.float64)).exp()), 3)
        3.099
    """
    lo, hi = PRIOR_RANGE
    log_beta = math.lgamma(PRIOR_P) + math.lgamma(PRIOR_Q) - math.lgamma(PRIOR_P + PRIOR_Q)
    kappa = (-xi - lo) / (hi - lo)  # in (0, 1)
    inside = (kappa > 0) & (kappa < 1)
    k = kappa.clamp(1e-300, 1 - 1e-16)
    value = (PRIOR_P - 1) * torch.log(k) + (PRIOR_Q - 1) * torch.log1p(-k) - log_beta
    return torch.where(inside, value - math.log(hi - lo), torch.full_like(value, -math.inf))


def fit_gpd(z: np.ndarray, prior: bool = False) -> tuple[float, float]:
    r"""Maximum-likelihood shape :math:`\xi` and scale :math:`\beta` of a generalized Pareto
    distribution, :math:`P(Z > z) = (1 + \xi z / \beta)^{-1/\xi}`, fitted to exceedances
    ``z > 0``; with ``prior``, the generalized maximum-likelihood (posterior mode) under
    :func:`log_shape_prior`, :math:`\xi` in ``PRIOR_RANGE``.

    The negative log-likelihood is minimised over :math:`(\xi, \log\beta)` by L-BFGS in float64,
    with :math:`\xi` kept in ``XI_RANGE``, from the method-of-moments start.

    Example:
        >>> rng = np.random.default_rng(0)
        >>> z = 0.5 * ((1 - rng.random(200_000)) ** -0.2 - 1) / 0.2  # xi = 0.2, beta = 0.5
        >>> [round(x, 2) for x in fit_gpd(z)]
        [0.2, 0.5]
    """
    z = np.asarray(z, dtype=np.float64)
    if z.ndim != 1 or len(z) < 2 or not np.all(np.isfinite(z)) or np.any(z <= 0):
        raise ValueError("fit_gpd needs at least two finite, positive exceedances")
    mean, var = float(z.mean()), float(z.var())
    lo, hi = PRIOR_RANGE if prior else XI_RANGE
    xi0 = float(np.clip(0.5 * (1 - mean**2 / var), lo + 0.05, hi - 0.05))
    # xi = lo + (hi - lo) * sigmoid(u): bounded without constraints
    u = torch.tensor(math.log((xi0 - lo) / (hi - xi0)), dtype=torch.float64, requires_grad=True)
    log_beta = torch.tensor(math.log(mean * (1 - xi0)), dtype=torch.float64, requires_grad=True)
    data = torch.from_numpy(z)
    opt = torch.optim.LBFGS(
        [u, log_beta],
        max_iter=200,
        tolerance_grad=1e-12,
        tolerance_change=1e-14,
        line_search_fn="strong_wolfe",
    )

    def nll() -> Tensor:
        xi = lo + (hi - lo) * torch.sigmoid(u)
        t = 1 + xi * data / log_beta.exp()
        # outside the support (1 + xi z / beta <= 0) the likelihood is zero
        penalty = torch.relu(1e-12 - t).sum() * 1e12
        body = torch.where(
            xi.abs() < 1e-9, data / log_beta.exp(), (1 + 1 / xi) * torch.log(t.clamp_min(1e-300))
        )
        value = log_beta * len(data) + body.sum() + penalty
        return value - log_shape_prior(xi) if prior else value

    def closure() -> Tensor:
        opt.zero_grad()
        loss = nll()
        loss.backward()
        return loss

    opt.step(closure)
    xi = float(lo + (hi - lo) * torch.sigmoid(u.detach()))
    return xi, float(log_beta.detach().exp())


def gpd_quantile(excess_prob: Tensor, xi: float | Tensor, beta: Tensor | float) -> Tensor:
    r"""The excess over the threshold at which a GPD tail leaves ``excess_prob`` of the
    threshold's exceedances above: :math:`\beta ((1/p)^\xi - 1) / \xi`, and
    :math:`\beta \log(1/p)` at :math:`\xi = 0`. It is 0 at p = 1 and grows as p falls.
    ``xi`` may be a tensor (one shape a row, broadcasting against ``excess_prob``).

    Example:
        >>> gpd_quantile(torch.tensor([1.0, 0.1]), 0.0, 2.0)
        tensor([0.0000, 4.6052])
    """
    log_inv = torch.log(1 / excess_prob)
    if isinstance(xi, Tensor):
        small = xi.abs() < 1e-9  # the exponential limit, without 0 / 0
        safe = torch.where(small, torch.ones_like(xi), xi)
        return beta * torch.where(small, log_inv, torch.expm1(safe * log_inv) / safe)
    if abs(xi) < 1e-9:
        return beta * log_inv
    return beta * torch.expm1(xi * log_inv) / xi


def tail_levels(
    lower: float | None,
    inner: float | None,
    upper: float | None,
    min_exceedances: int,
    n_rows: int,
    fixed: Sequence[float] | None,
) -> tuple[float, float, float]:
    """The threshold and inner levels ``(lower, inner, upper)`` of ``tail=gpd`` for ``n_rows``
    held-out rows and a model with levels ``fixed`` (None: any level), checked before training.

    All three None: the outermost of :data:`AUTO_LEVELS` the model predicts at which the rows
    are expected to hold ``AUTO_MARGIN`` x ``min_exceedances`` beyond each threshold (so that a
    calibrated model's count falls short less than once in 10^4 fits). Given values are kept,
    and refused when even a calibrated model would leave fewer than ``min_exceedances``.

    Example:
        >>> tail_levels(None, None, None, 30, 31_996, None), tail_levels(None, None, None, 30,
        ...                                                               60_000, None)
        ((0.01, 0.05, 0.99), (0.001, 0.01, 0.999))
    """

    def predicted(*alphas: float) -> bool:
        return fixed is None or all(level_index(x, fixed) is not None for x in alphas)

    if lower is None:  # the config's cross-check has made them all null or all set
        fits = [(lo, inn) for lo, inn in AUTO_LEVELS if predicted(lo, inn, 1 - inn, 1 - lo)]
        for lo, inn in fits:
            if n_rows * lo >= AUTO_MARGIN * min_exceedances:
                return lo, inn, 1 - lo
        if not fits:
            raise TailqError(
                f"tail=gpd: the model's levels {list(fixed or [])} include none of"
                " the threshold and inner levels tail.lower/inner/upper can default"
                f" to ({AUTO_LEVELS}); set them to trained levels"
            )
        lo, _ = fits[-1]
        raise TailqError(
            f"tail.min_exceedances={min_exceedances}: the validation split's {n_rows:,} rows"
            f" hold only about {n_rows * lo:.0f} beyond the {lo:g} quantile, the innermost"
            " default threshold; use more data, or set tail.lower/inner/upper further inside"
        )
    for key, level in (
        ("tail.lower", lower),
        ("tail.inner", inner),
        ("tail.inner", 1 - inner),
        ("tail.upper", upper),
    ):
        if not predicted(level):
            raise TailqError(
                f"{key}={level:g}: not among the model's trained levels {fixed};"
                " set tail.lower/inner/upper to trained levels"
            )
    for key, level, share in (("tail.lower", lower, lower), ("tail.upper", upper, 1 - upper)):
        if n_rows * share < min_exceedances:
            raise TailqError(
                f"{key}={level:g}: the validation split's {n_rows:,} rows hold only about"
                f" {n_rows * share:.0f} beyond it, and the fit needs"
                f" tail.min_exceedances={min_exceedances}; move it inside, or null"
                " tail.lower/inner/upper to choose them from the data"
            )
    return float(lower), float(inner), float(upper)


@torch.no_grad()
def fit_tails(
    model: Any,
    s: Tensor,
    a: Tensor,
    lower: float,
    upper: float,
    inner: float,
    min_exceedances: int,
    batch: int = 65_536,
) -> dict:
    """Fit a GPD to each tail of each action dim of ``model`` on held-out rows ``(s, a)``.

    Lower tail of dim j: exceedances ``q_lower(s) - a_j`` of the rows below the model's
    ``lower`` quantile, divided by the state's local spread ``q_inner(s) - q_lower(s)``, so that
    the GPD scale is ``beta * spread(s)``; the upper tail mirrors it above ``upper`` with the
    spread ``q_upper(s) - q_{1 - inner}(s)``. Dim j > 0 is conditional on the true actions
    before it, as in training. Each side also records ``rate``, the share of the rows beyond
    the model's threshold quantile (the exceedance probability the tail extrapolates from),
    next to its ``nominal`` share ``lower`` (``1 - upper``).

    Returns:
        The tail parameters as :class:`GPDTail` takes them (JSON-ready).
    """
    if not 0 < lower < inner < 0.5 and 0.5 < 1 - inner < upper < 1:
        raise TailqError(
            f"tail=gpd needs 0 < tail.lower < tail.inner < 0.5 and 1 - tail.inner <"
            f" tail.upper < 1, got {lower:g}, {inner:g}, {upper:g}"
        )
    tail_levels(lower, inner, upper, 0, len(s), model.fixed_levels)  # the levels it predicts
    anchors = [lower, inner, 1 - inner, upper]
    q = held_out_quantiles(model, s, a, anchors, batch)  # (N, 4, D)
    a = a.double().cpu()
    dims = []
    for j in range(a.shape[1]):
        sides = {}
        for side, over, spread in (
            ("lower", q[:, 0, j] - a[:, j], q[:, 1, j] - q[:, 0, j]),
            ("upper", a[:, j] - q[:, 3, j], q[:, 3, j] - q[:, 2, j]),
        ):
            keep = (over > 0) & (spread > 0)  # a crossing base's rows have no scale to fit
            n = int(keep.sum())
            level = lower if side == "lower" else upper
            if n < min_exceedances:
                raise TailqError(
                    f"tail=gpd: only {n} held-out rows lie beyond the model's {level:g} quantile"
                    f" of action dim {j}; the fit needs tail.min_exceedances={min_exceedances}"
                    " (more data, or thresholds further inside)"
                )
            xi, beta = fit_gpd((over[keep] / spread[keep]).numpy())
            sides[side] = {
                "xi": xi,
                "beta": beta,
                "exceedances": n,
                "rate": float((over > 0).double().mean()),
                "nominal": lower if side == "lower" else 1 - upper,
            }
        dims.append(sides)
    return {"kind": "gpd", "lower": lower, "inner": inner, "upper": upper, "dims": dims}


def excess_share(beyond: Tensor | float, nominal: float, rate: float) -> Tensor:
    r"""The share :math:`p` of a threshold's exceedances beyond the level whose tail
    probability is ``beyond`` (:math:`1-\alpha` above, :math:`\alpha` below), for a
    threshold with tail probability ``nominal`` whose held-out exceedance ``rate`` is
    :math:`\zeta`; elementwise, in float64.

    In log-survival distance :math:`t = \log(\text{nominal}/\text{beyond}) \ge 0` and
    :math:`c = \log(\zeta/\text{nominal})`, :math:`\log(1/p) = \max(0,\ t + c \min(1,
    t/t_0))` with :math:`t_0` = :data:`JOIN`: from :math:`t_0` on the peaks-over-threshold
    :math:`p = \text{beyond}/\zeta` (Coles 2001, eq. 4.13), clamped to 1 (the threshold) where
    the threshold lies further out than claimed; before it, 1 at the threshold (continuous) and
    non-increasing in ``beyond`` (monotone quantiles) for either sign of :math:`c`.

    Example:
        >>> excess_share(torch.tensor([1e-4, 1e-3], dtype=torch.float64), 1e-3, 1e-3).round(
        ...     decimals=9).tolist()
        [0.1, 1.0]
        >>> round(float(excess_share(1e-5, 1e-3, 3.5e-3)), 9)  # POT: 1e-5 / 3.5e-3
        0.002857143
    """
    t = torch.log(nominal / torch.as_tensor(beyond, dtype=torch.float64))
    c = math.log(rate / nominal)
    return torch.exp(-(t + c * (t / JOIN).clamp(max=1.0)).clamp_min(0))


def beyond_of_share(share: Tensor, nominal: float, rate: float) -> Tensor:
    r"""The inverse of :func:`excess_share` in ``beyond``: the tail probability of the level
    whose exceedance share is ``share`` (the outermost such level where the join is flat).

    Example:
        >>> p = excess_share(torch.tensor([1e-6, 1e-4, 9e-4], dtype=torch.float64), 1e-3, 3.5e-3)
        >>> [round(x, 9) for x in beyond_of_share(p, 1e-3, 3.5e-3).tolist()]
        [1e-06, 0.0001, 0.0009]
    """
    log_inv = -torch.log(share.double())  # (…) >= 0
    c = math.log(rate / nominal)
    slope = 1 + c / JOIN  # of log(1/p) in t before the join
    t = log_inv - c
    if slope > 0:
        t = torch.where(log_inv <= JOIN * slope, log_inv / slope, t)
    return nominal * torch.exp(-t)


class GPDTail(nn.Module):
    r"""A fitted model whose quantiles beyond ``lower`` and ``upper`` follow GPD tails.

    For :math:`\alpha > \alpha_u`,
    :math:`\hat q_\alpha(s) = \hat q_{\alpha_u}(s) + \sigma(s)\,(p^{-\xi} - 1)/\xi` with
    :math:`\sigma(s) = \beta\,d(s)`, the local spread :math:`d(s) = \hat q_{\alpha_u}(s) -
    \hat q_{1-\alpha_i}(s)`, and mirrored below :math:`\alpha_l` with :math:`d(s) =
    \hat q_{\alpha_i}(s) - \hat q_{\alpha_l}(s)` (:meth:`gpd`; a conditional tail,
    :class:`~tailq.models.conditional_tail.ConditionalGPDTail`, gives :math:`\sigma(s)` and
    :math:`\xi(s)` a row); between the thresholds, the base model's quantiles. :math:`p` is
    the share of the threshold's exceedances beyond the level, from the held-out exceedance
    rate :math:`\zeta` of the base's threshold quantile (:func:`excess_share`): exactly
    :math:`(1-\alpha)/\zeta` from a decade beyond the threshold, so a base whose threshold
    quantile is off still gets the right far quantiles. The tail is continuous at the
    threshold (the excess is 0 there) and non-decreasing in :math:`\alpha` (flat where the
    spread is not positive).

    Arguments:
        base: The fitted model (any :class:`~tailq.models.base.QuantileModel`).
        params: What :func:`fit_tails` returned (``inner_lower`` / ``inner_upper``, where
            given, are each side's inner level; else both are ``inner``). ``tails``, where
            given, says per side whether the GPD (``"gpd"``, the default) or the base's own
            law (``"base"``: no GPD on that side, the fitted one kept as a record) governs
            beyond the threshold (a conditional tail's choice, docs/models.md).
    """

    def __init__(self, base: nn.Module, params: dict) -> None:
        super().__init__()
        try:
            self.lower, self.upper = float(params["lower"]), float(params["upper"])
            self.inner_lower = float(params.get("inner_lower", params["inner"]))
            self.inner_upper = float(params.get("inner_upper", params["inner"]))
            sides = [
                (float(d[k]["xi"]), float(d[k]["beta"]), float(d[k]["rate"]))
                for d in params["dims"]
                for k in ("lower", "upper")
            ]
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"not GPD tail parameters ({type(err).__name__}: {err})") from None
        if len(params["dims"]) != base.n_actions or not all(
            b > 0 and 0 < r < 1 for _, b, r in sides
        ):
            raise ValueError(
                f"not GPD tail parameters for {base.n_actions} action dims with"
                " positive scales and exceedance rates in (0, 1)"
            )
        self.inner = self.inner_lower  # the lower side's, as runs before per-side inners named it
        tails = params.get("tails") or {}
        if not isinstance(tails, dict) or not set(tails.values()) <= {"gpd", "base"}:
            raise ValueError(f"not GPD tail parameters: tails {tails!r} (per side gpd|base)")
        # the levels beyond which the GPD governs: 0 / 1 (never) on a side left to the base
        self.cut_lower = self.lower if tails.get("lower", "gpd") == "gpd" else 0.0
        self.cut_upper = self.upper if tails.get("upper", "gpd") == "gpd" else 1.0
        self.base, self.params = base, params
        self.kind, self.n_actions = base.kind, base.n_actions
        # the base quantiles the tails stand on: thresholds and the spreads' inner levels
        self.anchors = [self.lower, self.inner_lower, 1 - self.inner_upper, self.upper]

    @property
    def fixed_levels(self) -> list[float] | None:
        """The base's levels inside the thresholds (any level beyond them, see :meth:`predicts`)."""
        return self.base.fixed_levels

    def predicts(self, alpha: float) -> bool:
        """Whether the model gives level ``alpha``: any level beyond the thresholds, else the
        base's."""
        fixed = self.base.fixed_levels
        return (
            alpha < self.cut_lower
            or alpha > self.cut_upper
            or fixed is None
            or level_index(alpha, fixed) is not None
        )

    def gpd(
        self, j: int, side: str, s: Tensor, threshold: Tensor, spread: Tensor
    ) -> tuple[Tensor, float | Tensor]:
        """Dim j's GPD scale (n,) and shape (a float here; (n,) for a conditional tail) on the
        ``side`` ("lower" | "upper") at states ``s`` (n, F), given the base's threshold
        quantile (n,) and its local spread (n,) there, clamped at 0 (a crossing base gets a
        flat tail, never a decreasing one)."""
        par = self.params["dims"][j][side]
        return par["beta"] * spread.clamp_min(0), par["xi"]

    def sides(self, j: int, s: Tensor, q: Tensor) -> tuple[tuple, tuple]:
        """Dim j's (threshold, scale, shape, rate) below and above, from anchors q (n, 4, D)."""
        dim = self.params["dims"][j]
        lo = q[:, 0, j], *self.gpd(j, "lower", s, q[:, 0, j], q[:, 1, j] - q[:, 0, j])
        hi = q[:, 3, j], *self.gpd(j, "upper", s, q[:, 3, j], q[:, 3, j] - q[:, 2, j])
        return (*lo, dim["lower"]["rate"]), (*hi, dim["upper"]["rate"])

    def _tail(self, s: Tensor, alphas: Tensor, a_cond: Tensor | None) -> Tensor:
        """Quantiles (N, K, D) at levels all beyond the thresholds."""
        n, d = len(s), self.n_actions
        out = torch.empty(n, len(alphas), d, dtype=s.dtype, device=s.device)
        # the anchors depend on the level only where later dims follow this level's earlier ones
        chained = a_cond is None and d > 1
        fixed = None if chained else self.base.quantiles(s, self.anchors, a_cond=a_cond)
        fixed_sides = None if chained else [self.sides(j, s, fixed) for j in range(d)]
        for k, alpha in enumerate(alphas.tolist()):
            cond = torch.zeros(n, d, dtype=s.dtype, device=s.device) if chained else a_cond
            for j in range(d):
                (t_lo, sig_lo, xi_lo, r_lo), (t_hi, sig_hi, xi_hi, r_hi) = (
                    self.sides(j, s, self.base.quantiles(s, self.anchors, a_cond=cond))
                    if chained
                    else fixed_sides[j]
                )
                if alpha > self.cut_upper:
                    p = excess_share(1 - alpha, 1 - self.upper, r_hi)
                    out[:, k, j] = t_hi + gpd_quantile(p, xi_hi, sig_hi)
                else:
                    p = excess_share(alpha, self.lower, r_lo)
                    out[:, k, j] = t_lo - gpd_quantile(p, xi_lo, sig_lo)
                if chained and j + 1 < d:
                    cond = cond.clone()
                    cond[:, j] = out[:, k, j]
        return out

    @torch.no_grad()
    def quantiles(
        self, s: Tensor, alphas: Sequence[float] | Tensor, a_cond: Tensor | None = None
    ) -> Tensor:
        """Quantiles (N, L, D) in m/s^2, as :meth:`QuantileModel.quantiles`."""
        as_alphas(alphas, s)  # checks the levels
        levels = torch.as_tensor(alphas, dtype=torch.float64).reshape(-1).cpu()  # (L,)
        beyond = (levels < self.cut_lower) | (levels > self.cut_upper)
        out = torch.empty(len(s), len(levels), self.n_actions, dtype=s.dtype, device=s.device)
        if (~beyond).any():
            out[:, ~beyond] = self.base.quantiles(s, levels[~beyond].tolist(), a_cond=a_cond).to(
                s.dtype
            )
        if beyond.any():
            out[:, beyond] = self._tail(s, levels[beyond], a_cond)
        return out

    @torch.no_grad()
    def tail_params(
        self, s: Tensor, a_cond: Tensor | None = None
    ) -> dict[tuple[int, str], tuple[Tensor, Tensor, Tensor, float]]:
        """Each GPD tail's parameters at states ``s`` (N, F): ``{(dim, "lower" | "upper"):
        (threshold (N,), sigma (N,), xi (N,), rate)}``, in m/s^2 (a side left to the base's own
        tail has none); the tail beyond the threshold quantile
        is ``rate`` times a GPD(xi, sigma) of the excess (mirrored below). Dim j > 0 is
        conditional on ``a_cond[:, :j]`` (the observed actions, for exceedance checks;
        default zeros)."""
        if a_cond is None and self.n_actions > 1:
            a_cond = s.new_zeros(len(s), self.n_actions)
        q = self.base.quantiles(s, self.anchors, a_cond=a_cond)  # (N, 4, D)
        out = {}
        gpd = {"lower": self.cut_lower > 0, "upper": self.cut_upper < 1}
        for j in range(self.n_actions):
            for side, (t, sigma, xi, rate) in zip(
                ("lower", "upper"), self.sides(j, s, q), strict=True
            ):
                if not gpd[side]:  # the base's own tail: no GPD there to check
                    continue
                out[(j, side)] = (
                    t,
                    sigma,
                    torch.as_tensor(xi, dtype=sigma.dtype, device=sigma.device).expand_as(t),
                    float(rate),
                )
        return out

    @torch.no_grad()
    def quantiles_at(self, s: Tensor, u: Tensor, a_cond: Tensor | None = None) -> Tensor:
        """Quantiles (N, D) at per-row levels ``u`` (N, D): the base's inside the thresholds,
        the GPD tails beyond them, as :meth:`QuantileModel.quantiles_at`."""
        out = self.base.quantiles_at(s, u.clamp(self.cut_lower, self.cut_upper), a_cond).to(s.dtype)
        beyond = (u < self.cut_lower) | (u > self.cut_upper)  # (N, D)
        rows = beyond.any(-1)
        if rows.any():
            s_rows = s[rows]
            q = self.base.quantiles(
                s_rows, self.anchors, a_cond=None if a_cond is None else a_cond[rows]
            ).to(s.dtype)  # (n, 4, D)
            v = u[rows].double()
            tail = out[rows]
            for j in range(self.n_actions):
                (t_lo, sig_lo, xi_lo, r_lo), (t_hi, sig_hi, xi_hi, r_hi) = self.sides(j, s_rows, q)
                up = t_hi + gpd_quantile(
                    excess_share(1 - v[:, j], 1 - self.upper, r_hi), xi_hi, sig_hi
                )
                down = t_lo - gpd_quantile(excess_share(v[:, j], self.lower, r_lo), xi_lo, sig_lo)
                tail[:, j] = torch.where(
                    v[:, j] > self.cut_upper,
                    up.to(s.dtype),
                    torch.where(v[:, j] < self.cut_lower, down.to(s.dtype), tail[:, j]),
                )
            out[rows] = tail
        return out

    @torch.no_grad()
    def cdf(self, s: Tensor, a: Tensor) -> Tensor:
        """The level (N, D) of each observed action, dim j given ``a[:, :j]``: the GPD's tail
        probability beyond the thresholds, the base's :meth:`cdf` between them."""
        q = self.base.quantiles(s, self.anchors, a_cond=a)  # (N, 4, D)
        inside = self.base.cdf(s, a).double().clamp(self.cut_lower, self.cut_upper)  # (N, D)
        x, out = a.double(), []
        for j in range(self.n_actions):
            (t_lo, sig_lo, xi_lo, r_lo), (t_hi, sig_hi, xi_hi, r_hi) = (
                tuple(v.double() if isinstance(v, Tensor) else v for v in side)
                for side in self.sides(j, s, q)
            )
            up = 1 - beyond_of_share(
                _gpd_survival(x[:, j] - t_hi, xi_hi, sig_hi), 1 - self.upper, r_hi
            )
            down = beyond_of_share(_gpd_survival(t_lo - x[:, j], xi_lo, sig_lo), self.lower, r_lo)
            above = (x[:, j] > t_hi) & (self.cut_upper < 1)  # a base side: the base's cdf
            below = (x[:, j] < t_lo) & (self.cut_lower > 0)
            out.append(torch.where(above, up, torch.where(below, down, inside[:, j])))
        return torch.stack(out, -1).to(s.dtype)

    @torch.no_grad()
    def sample(self, s: Tensor, n: int, generator: torch.Generator | None = None) -> Tensor:
        """Draws (N, n, D) by inverse transform through :meth:`quantiles_at`, dim j given the
        draws of the dims before it."""
        rows, d = s.shape[0], self.n_actions
        s_rep = s.repeat_interleave(n, dim=0)  # (N n, F)
        u = torch.rand(rows * n, d, generator=generator, device=s.device, dtype=s.dtype)
        x = s.new_zeros(rows * n, d)
        for j in range(d):  # dim j reads x[:, :j] only
            x[:, j] = self.quantiles_at(s_rep, u, x)[:, j]
        return x.reshape(rows, n, d)


def _gpd_survival(excess: Tensor, xi: float | Tensor, beta: Tensor) -> Tensor:
    r"""The share :math:`(1 + \xi z / \beta)^{-1/\xi}` of a GPD's exceedances beyond ``excess``
    :math:`z > 0` (:math:`e^{-z/\beta}` at :math:`\xi = 0`; 0 past a finite endpoint), the
    inverse of :func:`gpd_quantile`."""
    z = excess.clamp_min(0) / beta
    if isinstance(xi, Tensor):
        small = xi.abs() < 1e-9
        safe = torch.where(small, torch.ones_like(xi), xi)
        return torch.where(small, torch.exp(-z), (1 + safe * z).clamp_min(0) ** (-1 / safe))
    if abs(xi) < 1e-9:
        return torch.exp(-z)
    return (1 + xi * z).clamp_min(0) ** (-1 / xi)
