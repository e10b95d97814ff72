"""The importance-sampling estimate of p per scenario and pooled, its CIs and its efficiency."""

from __future__ import annotations

import numpy as np
import pandas as pd

__all__ = ["Z95", "estimate", "scenario_estimates", "pooled"]

Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile


def _log10_mean(log_y: np.ndarray, n: int) -> float | None:
    """log10 of Σ exp(log_y) / n, in log space (p̂ underflows float64 below ~1e-308)."""
    if not len(log_y) or not np.isfinite(np.max(log_y)):
        return None
    return float((np.logaddexp.reduce(log_y) - np.log(n)) / np.log(10.0))


def _summary(
    p: float, var: float, y: np.ndarray, used: float, zero_upper: float | None, n: int
) -> dict:
    """Estimate, 95 % CI, relative half-width, ESS, largest weight share and acceleration."""
    sd = float(np.sqrt(max(var, 0.0)))
    total = float(y.sum())
    if p > 0:
        ci = [max(0.0, p - Z95 * sd), p + Z95 * sd]
        rel = Z95 * sd / p
        # plain MC's variance p (1 - p) / n equals ours at n = p (1 - p) / var
        plain = p * (1 - p) / var if var > 0 else np.inf
        accel = plain / used
    else:  # no event: the naturalistic share of the rollouts bounds p (rule of three)
        ci, rel, plain, accel = [0.0, zero_upper], None, None, None
    return {
        "estimate": p,
        "variance": var,
        "ci": ci,
        "rel_half_width": rel,
        "ess": total**2 / float(np.sum(y**2)) if total > 0 else 0.0,
        "max_weight_share": float(y.max()) / total if total > 0 else None,
        "plain_mc_rollouts": plain,
        "rollouts": used,
        "acceleration": accel,
        "samples": n,
        "event_rollouts": int(np.count_nonzero(y)),
    }


def scenario_estimates(
    samples: pd.DataFrame, ce_rollouts: np.ndarray, defensive: float
) -> list[dict]:
    """Per scenario: the mean of w·1{event} over its final-stage rollouts, its variance
    (sample variance / n), and the efficiency against plain Monte Carlo with the CE stages'
    rollouts of the scenario counted."""
    out = []
    for s, g in samples.groupby("scenario", sort=True):
        y = np.where(g["event"].to_numpy(), np.exp(g["log_w"].to_numpy()), 0.0)
        n = len(y)
        upper = 3.0 / (defensive * n) if defensive > 0 else None
        row = _summary(
            float(y.mean()), float(y.var(ddof=1)) / n, y, float(n + ce_rollouts[int(s)]), upper, n
        )
        log_y = g["log_w"].to_numpy()[g["event"].to_numpy()]
        out.append({"scenario": int(s), **row, "log10_estimate": _log10_mean(log_y, n)})
    return out


def pooled(per: list[dict], samples: pd.DataFrame, n_boot: int, seed: int) -> dict:
    """The average over the drawn scenarios, its weighted-sample CI (the scenarios' variances
    added) and a percentile CI resampling the scenarios (the spread of p between them)."""
    p_s = np.array([r["estimate"] for r in per])
    var = sum(r["variance"] for r in per) / len(per) ** 2
    y = np.where(samples["event"].to_numpy(), np.exp(samples["log_w"].to_numpy()), 0.0)
    out = _summary(float(p_s.mean()), var, y, float(sum(r["rollouts"] for r in per)), None, len(y))
    logs = np.array([-np.inf if r["log10_estimate"] is None else r["log10_estimate"] for r in per])
    out["log10_estimate"] = _log10_mean(logs * np.log(10.0), len(per))
    if out["estimate"] == 0:
        uppers = [r["ci"][1] for r in per]
        out["ci"][1] = None if None in uppers else float(np.mean(uppers))
    if n_boot > 0:
        rng = np.random.default_rng(seed)
        draws = p_s[rng.integers(0, len(p_s), (n_boot, len(p_s)))].mean(axis=1)
        out["ci_scenario_bootstrap"] = [
            float(np.quantile(draws, 0.025)),
            float(np.quantile(draws, 0.975)),
        ]
    else:
        out["ci_scenario_bootstrap"] = None
    return out


def estimate(
    samples: pd.DataFrame, ce_rollouts: np.ndarray, defensive: float, n_boot: int, seed: int
) -> dict:
    """``pooled`` and ``per_scenario`` estimates of the final-stage samples (columns
    ``scenario, log_w, event``)."""
    per = scenario_estimates(samples, ce_rollouts, defensive)
    return {"pooled": pooled(per, samples, n_boot, seed), "per_scenario": per}
