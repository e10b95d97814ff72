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

__all__ = ["fit_gpd", "gpd_quantile", "fit_tails", "GPDTail"]

XI_RANGE = (-0.5, 1.0)  # shapes beyond: no finite variance (xi >= 1) or a poorly posed MLE


def fit_gpd(z: np.ndarray) -> tuple[float, float]:
    r"""Maximum-likelihood shape :math:`\xi` and scale :math:`\beta` of a generalized Pareto
    distribution, :math:`P(Z > z) = (1 + \xi z / \beta)^{-1/\xi}`, fitted to exceedances
    ``z > 0``.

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
    xi0 = float(np.clip(0.5 * (1 - mean**2 / var), XI_RANGE[0] + 0.05, XI_RANGE[1] - 0.05))
    lo, hi = XI_RANGE
    # xi = lo + (hi - lo) * sigmoid(u): bounded without constraints
    u = torch.tensor(math.log((xi0 - lo) / (hi - xi0)), dtype=torch.float64, requires_grad=True)
    log_beta = torch.tensor(math.log(mean * (1 - xi0)), dtype=torch.float64, requires_grad=True)
    data = torch.from_numpy(z)
    opt = torch.optim.LBFGS([u, log_beta], max_iter=200, tolerance_grad=1e-12,
                            tolerance_change=1e-14, line_search_fn="strong_wolfe")

    def nll() -> Tensor:
        xi = lo + (hi - lo) * torch.sigmoid(u)
        t = 1 + xi * data / log_beta.exp()
        # outside the support (1 + xi z / beta <= 0) the likelihood is zero
        penalty = torch.relu(1e-12 - t).sum() * 1e12
        body = torch.where(xi.abs() < 1e-9, data / log_beta.exp(),
                           (1 + 1 / xi) * torch.log(t.clamp_min(1e-300)))
        return log_beta * len(data) + body.sum() + penalty

    def closure() -> Tensor:
        opt.zero_grad()
        loss = nll()
        loss.backward()
        return loss

    opt.step(closure)
    xi = float(lo + (hi - lo) * torch.sigmoid(u.detach()))
    return xi, float(log_beta.detach().exp())


def gpd_quantile(excess_prob: Tensor, xi: float, beta: Tensor | float) -> Tensor:
    r"""The excess over the threshold at which a GPD tail leaves ``excess_prob`` of the
    threshold's exceedances above: :math:`\beta ((1/p)^\xi - 1) / \xi`, and
    :math:`\beta \log(1/p)` at :math:`\xi = 0`. It is 0 at p = 1 and grows as p falls.

    Example:
        >>> gpd_quantile(torch.tensor([1.0, 0.1]), 0.0, 2.0)
        tensor([0.0000, 4.6052])
    """
    log_inv = torch.log(1 / excess_prob)
    if abs(xi) < 1e-9:
        return beta * log_inv
    return beta * torch.expm1(xi * log_inv) / xi


@torch.no_grad()
def fit_tails(model: Any, s: Tensor, a: Tensor, lower: float, upper: float, inner: float,
              min_exceedances: int, batch: int = 65_536) -> dict:
    """Fit a GPD to each tail of each action dim of ``model`` on held-out rows ``(s, a)``.

    Lower tail of dim j: exceedances ``q_lower(s) - a_j`` of the rows below the model's
    ``lower`` quantile, divided by the state's local spread ``q_inner(s) - q_lower(s)``, so that
    the GPD scale is ``beta * spread(s)``; the upper tail mirrors it above ``upper`` with the
    spread ``q_upper(s) - q_{1 - inner}(s)``. Dim j > 0 is conditional on the true actions
    before it, as in training.

    Returns:
        The tail parameters as :class:`GPDTail` takes them (JSON-ready).
    """
    if not 0 < lower < inner < 0.5 and 0.5 < 1 - inner < upper < 1:
        raise TailqError(f"tail=gpd needs 0 < tail.lower < tail.inner < 0.5 and 1 - tail.inner <"
                         f" tail.upper < 1, got {lower:g}, {inner:g}, {upper:g}")
    anchors = [lower, inner, 1 - inner, upper]
    fixed = model.fixed_levels
    for level in anchors:
        if fixed is not None and level_index(level, fixed) is None:
            raise TailqError(f"tail=gpd: level {level:g} is not among the model's trained levels"
                             f" {fixed}; set tail.lower/inner/upper to trained levels")
    q = held_out_quantiles(model, s, a, anchors, batch)  # (N, 4, D)
    a = a.double().cpu()
    dims = []
    for j in range(a.shape[1]):
        sides = {}
        for side, over, spread in (("lower", q[:, 0, j] - a[:, j], q[:, 1, j] - q[:, 0, j]),
                                   ("upper", a[:, j] - q[:, 3, j], q[:, 3, j] - q[:, 2, j])):
            keep = (over > 0) & (spread > 0)
            n = int(keep.sum())
            if n < min_exceedances:
                raise TailqError(
                    f"tail=gpd: only {n} held-out rows lie beyond the model's"
                    f" {lower if side == 'lower' else upper:g} quantile of action dim {j};"
                    f" the fit needs tail.min_exceedances={min_exceedances} (more data, or"
                    " thresholds further inside)")
            xi, beta = fit_gpd((over[keep] / spread[keep]).numpy())
            sides[side] = {"xi": xi, "beta": beta, "exceedances": n,
                           "rate": n / len(a)}  # the model's held-out exceedance rate
        dims.append(sides)
    return {"kind": "gpd", "lower": lower, "inner": inner, "upper": upper, "dims": dims}


class GPDTail(nn.Module):
    r"""A fitted model whose quantiles beyond ``lower`` and ``upper`` follow GPD tails.

    For :math:`\alpha > \alpha_u`,
    :math:`\hat q_\alpha(s) = \hat q_{\alpha_u}(s) + \beta\,d(s)\,
    \big(((1-\alpha_u)/(1-\alpha))^{\xi} - 1\big)/\xi` with the local spread
    :math:`d(s) = \hat q_{\alpha_u}(s) - \hat q_{1-\alpha_i}(s)`, and mirrored below
    :math:`\alpha_l` with :math:`d(s) = \hat q_{\alpha_i}(s) - \hat q_{\alpha_l}(s)`; between
    the thresholds, the base model's quantiles. The tail is continuous at the threshold (the
    excess is 0 there) and increasing in :math:`\alpha` where the spread is positive.

    Arguments:
        base: The fitted model (any :class:`~tailq.models.base.QuantileModel`).
        params: What :func:`fit_tails` returned.
    """

    def __init__(self, base: nn.Module, params: dict) -> None:
        super().__init__()
        try:
            self.lower, self.inner, self.upper = (float(params[k]) for k in ("lower", "inner",
                                                                              "upper"))
            sides = [(float(d[k]["xi"]), float(d[k]["beta"])) for d in params["dims"]
                     for k in ("lower", "upper")]
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"not GPD tail parameters ({type(err).__name__}: {err})") from None
        if len(params["dims"]) != base.n_actions or not all(b > 0 for _, b in sides):
            raise ValueError(f"not GPD tail parameters for {base.n_actions} action dims with"
                             " positive scales")
        self.base, self.params = base, params
        self.kind, self.n_actions = base.kind, base.n_actions

    @property
    def fixed_levels(self) -> list[float] | None:
        """The base's levels inside the thresholds (any level beyond them, see :meth:`predicts`)."""
        return self.base.fixed_levels

    def predicts(self, alpha: float) -> bool:
        """Whether the model gives level ``alpha``: any level beyond the thresholds, else the
        base's."""
        fixed = self.base.fixed_levels
        return (alpha < self.lower or alpha > self.upper or fixed is None
                or level_index(alpha, fixed) is not None)

    def _tail(self, s: Tensor, alphas: Tensor, a_cond: Tensor | None) -> Tensor:
        """Quantiles (N, K, D) at levels all beyond the thresholds."""
        anchors = [self.lower, self.inner, 1 - self.inner, self.upper]
        n, d = len(s), self.n_actions
        out = torch.empty(n, len(alphas), d, dtype=s.dtype, device=s.device)
        # the anchors depend on the level only where later dims follow this level's earlier ones
        chained = a_cond is None and d > 1
        fixed = None if chained else self.base.quantiles(s, anchors, a_cond=a_cond)  # (N, 4, D)
        for k, alpha in enumerate(alphas.tolist()):
            cond = torch.zeros(n, d, dtype=s.dtype, device=s.device) if chained else a_cond
            for j in range(d):
                q = (self.base.quantiles(s, anchors, a_cond=cond) if chained else fixed)[:, :, j]
                # a crossing base (negative spread) gets a flat tail, never a decreasing one
                if alpha > self.upper:
                    side = self.params["dims"][j]["upper"]
                    spread = (q[:, 3] - q[:, 2]).clamp_min(0)
                    p = torch.tensor((1 - alpha) / (1 - self.upper), dtype=torch.float64)
                    out[:, k, j] = q[:, 3] + gpd_quantile(p, side["xi"], side["beta"] * spread)
                else:
                    side = self.params["dims"][j]["lower"]
                    spread = (q[:, 1] - q[:, 0]).clamp_min(0)
                    p = torch.tensor(alpha / self.lower, dtype=torch.float64)
                    out[:, k, j] = q[:, 0] - gpd_quantile(p, side["xi"], side["beta"] * spread)
                if chained and j + 1 < d:
                    cond = cond.clone()
                    cond[:, j] = out[:, k, j]
        return out

    @torch.no_grad()
    def quantiles(self, s: Tensor, alphas: Sequence[float] | Tensor,
                  a_cond: Tensor | None = None) -> Tensor:
        """Quantiles (N, L, D) in m/s^2, as :meth:`QuantileModel.quantiles`."""
        as_alphas(alphas, s)  # checks the levels
        levels = torch.as_tensor(alphas, dtype=torch.float64).reshape(-1).cpu()  # (L,)
        beyond = (levels < self.lower) | (levels > self.upper)
        out = torch.empty(len(s), len(levels), self.n_actions, dtype=s.dtype, device=s.device)
        if (~beyond).any():
            out[:, ~beyond] = self.base.quantiles(s, levels[~beyond].tolist(),
                                                  a_cond=a_cond).to(s.dtype)
        if beyond.any():
            out[:, beyond] = self._tail(s, levels[beyond], a_cond)
        return out

    def _sides(self, j: int, q: Tensor) -> tuple[dict, Tensor, dict, Tensor]:
        """Dim j's lower and upper tail parameters and spreads (n,) from anchors q (n, 4, D)."""
        dim = self.params["dims"][j]
        return (dim["lower"], (q[:, 1, j] - q[:, 0, j]).clamp_min(0),
                dim["upper"], (q[:, 3, j] - q[:, 2, j]).clamp_min(0))

    @torch.no_grad()
    def quantiles_at(self, s: Tensor, u: Tensor, a_cond: Tensor | None = None) -> Tensor:
        """Quantiles (N, D) at per-row levels ``u`` (N, D): the base's inside the thresholds,
        the GPD tails beyond them, as :meth:`QuantileModel.quantiles_at`."""
        out = self.base.quantiles_at(s, u.clamp(self.lower, self.upper), a_cond).to(s.dtype)
        beyond = (u < self.lower) | (u > self.upper)  # (N, D)
        rows = beyond.any(-1)
        if rows.any():
            anchors = [self.lower, self.inner, 1 - self.inner, self.upper]
            q = self.base.quantiles(s[rows], anchors, a_cond=None if a_cond is None
                                    else a_cond[rows]).to(s.dtype)  # (n, 4, D)
            v = u[rows].double()
            tail = out[rows]
            for j in range(self.n_actions):
                lo, lo_spread, hi, hi_spread = self._sides(j, q)
                up = q[:, 3, j] + gpd_quantile((1 - v[:, j]) / (1 - self.upper), hi["xi"],
                                               hi["beta"] * hi_spread)
                down = q[:, 0, j] - gpd_quantile(v[:, j] / self.lower, lo["xi"],
                                                 lo["beta"] * lo_spread)
                tail[:, j] = torch.where(v[:, j] > self.upper, up.to(s.dtype),
                                         torch.where(v[:, j] < self.lower, down.to(s.dtype),
                                                     tail[:, j]))
            out[rows] = tail
        return out

    @torch.no_grad()
    def cdf(self, s: Tensor, a: Tensor) -> Tensor:
        """The level (N, D) of each observed action, dim j given ``a[:, :j]``: the GPD's tail
        probability beyond the thresholds, the base's :meth:`cdf` between them."""
        anchors = [self.lower, self.inner, 1 - self.inner, self.upper]
        q = self.base.quantiles(s, anchors, a_cond=a).double()  # (N, 4, D)
        inside = self.base.cdf(s, a).double().clamp(self.lower, self.upper)  # (N, D)
        x, out = a.double(), []
        for j in range(self.n_actions):
            lo, lo_spread, hi, hi_spread = self._sides(j, q)
            up = 1 - (1 - self.upper) * _gpd_survival(x[:, j] - q[:, 3, j], hi["xi"],
                                                      hi["beta"] * hi_spread)
            down = self.lower * _gpd_survival(q[:, 0, j] - x[:, j], lo["xi"],
                                              lo["beta"] * lo_spread)
            out.append(torch.where(x[:, j] > q[:, 3, j], up, torch.where(
                x[:, j] < q[:, 0, j], down, inside[:, j])))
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


def _gpd_survival(excess: Tensor, xi: float, beta: Tensor) -> Tensor:
    r"""The share :math:`(1 + \xi z / \beta)^{-1/\xi}` of a GPD's exceedances beyond ``excess``
    :math:`z > 0` (:math:`e^{-z/\beta}` at :math:`\xi = 0`; 0 past a finite endpoint), the
    inverse of :func:`gpd_quantile`."""
    z = excess.clamp_min(0) / beta
    if abs(xi) < 1e-9:
        return torch.exp(-z)
    return (1 + xi * z).clamp_min(0) ** (-1 / xi)
