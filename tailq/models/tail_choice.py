"""Choosing between fitted tails on held-out rows: the one-standard-error rule, and the base's
own tail against a GPD by censored likelihood and a calibration check a decade further out."""

from __future__ import annotations

import copy
import math
from typing import Any

import torch
from torch import Tensor

from tailq.models.tail_net import gpd_nll, log_survival

__all__ = [
    "DENSITY_STEP",
    "prefer_state",
    "base_log_density",
    "censored_deviance",
    "far_calibration",
    "own_tail_choice",
]

DENSITY_STEP = 1e-3  # m/s^2: the central difference of a base's cdf that gives its density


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


def censored_deviance(
    fit: dict, s: Tensor, a: Tensor, q: Tensor, out_thr: Tensor, side: str
) -> Tensor:
    r"""-2 x the censored log-likelihood (Diks, Panchenko & van Dijk 2011) of each row (n,)
    of one dim under a fitted POT tail (its chosen net) on anchors ``q`` (n, 2): beyond the
    outermost threshold ``out_thr`` (n,), the tail's density :math:`\zeta f(z)`; inside it,
    :math:`1 - \zeta S(z_{out})`, the tail's probability of not getting there."""
    sign = -1.0 if side == "lower" else 1.0
    thr, inn = q[:, 0], q[:, 1]
    spread = (sign * (thr - inn)).clamp_min(1e-12)  # a crossing base: a degenerate tail
    sigma, xi = fit["_nets"][fit["parametrisation"]](s, thr, spread)
    z = sign * (a - thr)
    log_p = math.log(fit["rate"]) + log_survival((sign * (out_thr - thr)).clamp_min(0), sigma, xi)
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


def own_tail_choice(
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
        gpd += censored_deviance(
            fit, s[rows], a[rows, j], q[rows, 2 * k : 2 * k + 2, j], out_thr, side
        )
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
