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
    p: float, rel_var: float, y: np.ndarray, used: float, zero_upper: float | None, n: int
) -> dict:
    """Estimate, 95 % CI, relative half-width, ESS, largest weight share and acceleration,
    from p̂, its relative variance Var(p̂) / p̂² and the weighted event indicators ``y``
    scaled by any constant (the scale-free keys stay right where p̂'s weights underflow)."""
    events = int(np.count_nonzero(y))
    sd = p * float(np.sqrt(rel_var))
    if events:
        ci = [max(0.0, p - Z95 * sd), p + Z95 * sd]
        rel = Z95 * float(np.sqrt(rel_var))
        # plain MC's variance p (1 - p) / n equals ours at n = p (1 - p) / var
        plain = (1 - p) / (p * rel_var) if p > 0 and rel_var > 0 else np.inf
        accel = plain / used
    else:  # no event: the naturalistic share of the rollouts bounds p (rule of three)
        ci, rel, plain, accel = [0.0, zero_upper], None, None, None
    total = float(y.sum())
    return {
        "estimate": p,
        "variance": sd**2,
        "ci": ci,
        "rel_half_width": rel,
        "ess": total**2 / float(np.sum(y**2)) if events else 0.0,
        "max_weight_share": float(y.max()) / total if events else None,
        "plain_mc_rollouts": plain,
        "rollouts": used,
        "acceleration": accel,
        "samples": n,
        "event_rollouts": events,
    }


def _scaled(log_w: np.ndarray, event: np.ndarray) -> tuple[np.ndarray, float]:
    """The event indicators times the weights over the largest event weight, and its log."""
    top = float(log_w[event].max()) if event.any() else 0.0
    return np.where(event, np.exp(log_w - top), 0.0), top


def scenario_estimates(
    samples: pd.DataFrame, ce_rollouts: np.ndarray, defensive: float
) -> list[dict]:
    """Per scenario: the mean of w·1{event} over its final-stage rollouts, its variance
    (sample variance / n), and the efficiency against plain Monte Carlo with the tuning's
    rollouts of the scenario counted."""
    out = []
    for s, g in samples.groupby("scenario", sort=True):
        event, log_w = g["event"].to_numpy(), g["log_w"].to_numpy()
        y, top = _scaled(log_w, event)  # (n,) w 1{event} / e^top
        n = len(y)
        mean = float(y.mean())
        rel_var = float(y.var(ddof=1)) / n / mean**2 if mean > 0 else 0.0
        upper = 3.0 / (defensive * n) if defensive > 0 else None
        row = _summary(
            float(np.exp(top)) * mean, rel_var, y, float(n + ce_rollouts[int(s)]), upper, n
        )
        out.append({"scenario": int(s), **row, "log10_estimate": _log10_mean(log_w[event], n)})
    return out


def pooled(per: list[dict], samples: pd.DataFrame, n_boot: int, seed: int) -> dict:
    """The average over the drawn scenarios, its weighted-sample CI (the scenarios' variances
    added) and a percentile CI resampling the scenarios (the spread of p between them)."""
    p_s = np.array([r["estimate"] for r in per])
    logs = np.array([-np.inf if r["log10_estimate"] is None else r["log10_estimate"] for r in per])
    # Var(p̂) / p̂² = Σ_s Var_s / (Σ_s p_s)², with p_s relative to the largest (no underflow)
    w = 10.0 ** (logs - logs.max()) if np.isfinite(logs.max()) else np.zeros(len(per))
    rel = np.array([(r["rel_half_width"] or 0.0) / Z95 for r in per])
    rel_var = float(np.sum((rel * w) ** 2) / np.sum(w) ** 2) if w.sum() > 0 else 0.0
    y, _ = _scaled(samples["log_w"].to_numpy(), samples["event"].to_numpy())
    out = _summary(
        float(p_s.mean()), rel_var, y, float(sum(r["rollouts"] for r in per)), None, len(y)
    )
    out["log10_estimate"] = _log10_mean(logs * np.log(10.0), len(per))
    if not out["event_rollouts"]:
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
