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
from tailq.models.tail_choice import own_tail_choice, prefer_state
from tailq.models.tail_net import TailNet, gpd_nll, log_survival, train_net
from tailq.models.tails import AUTO_MARGIN, PRIOR_RANGE, XI_RANGE, GPDTail, fit_gpd

__all__ = [
    "CANDIDATES",
    "STOP_SHARE",
    "ConditionalGPDTail",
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
        trained = train_net(net, *parts, prior)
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
            per[name] = 2 * (gpd_nll(z, sigma, xi) + log_survival(z_out, sigma, xi))
        values.append(per)
    return values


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
    law beyond the threshold where the chosen GPD does not beat it
    (:func:`~tailq.models.tail_choice.own_tail_choice`; ``tails`` and
    ``choice[side]["own_tail"]`` record it).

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
            own_tail_choice(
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
