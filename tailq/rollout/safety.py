"""Safety of the vehicle under test: collision rates and min TTC with scenario-bootstrap CIs."""

from __future__ import annotations

import numpy as np
import pandas as pd

from tailq.evaluation.metrics import bootstrap_ratio

__all__ = ["ego_safety", "scenario_bootstrap"]


def scenario_bootstrap(
    values: np.ndarray, scenario: np.ndarray, stat, *, n_boot: int = 500, ci: float = 0.95,
    seed: int = 0,
) -> tuple[float | None, float | None, float | None]:
    """A statistic of rollout values and its percentile CI, resampling whole scenarios.

    Rollouts of one scenario share its leader and start, so they are resampled together.
    NaN values are left out (e.g. a min TTC that never closed).

    Example:
        >>> v = np.array([1.0, 2.0, 3.0, 4.0]); sc = np.array([0, 0, 1, 1])
        >>> est, lo, hi = scenario_bootstrap(v, sc, np.median, n_boot=200)
        >>> est, lo <= est <= hi
        (2.5, True)
    """
    values, scenario = np.asarray(values, np.float64), np.asarray(scenario)
    keep = np.isfinite(values)
    if not keep.any():
        return None, None, None
    values, scenario = values[keep], scenario[keep]
    if n_boot <= 0:
        return float(stat(values)), None, None
    ids, block = np.unique(scenario, return_inverse=True)
    members = [values[block == b] for b in range(len(ids))]
    rng = np.random.default_rng(seed)
    draws = [stat(np.concatenate([members[b] for b in rng.integers(0, len(ids), len(ids))]))
             for _ in range(n_boot)]
    lo, hi = np.quantile(draws, [(1 - ci) / 2, (1 + ci) / 2])
    return float(stat(values)), float(lo), float(hi)


def _rate(flag: np.ndarray, scenario: np.ndarray, n_boot: int, seed: int) -> dict:
    """A rate over rollouts and its CI, from per-scenario counts (bootstrap of a ratio)."""
    ids, block = np.unique(scenario, return_inverse=True)
    num = np.bincount(block, weights=flag.astype(np.float64), minlength=len(ids))[:, None]
    den = np.bincount(block, minlength=len(ids)).astype(np.float64)
    est, lo, hi = bootstrap_ratio(num, den, n_boot=n_boot, seed=seed)
    return {"rate": float(est[0]), "ci": [float(lo[0]), float(hi[0])]}


def ego_safety(per_rollout: pd.DataFrame, position: int, n_boot: int = 500,
               seed: int = 0) -> list[dict]:
    """Per arm (policy, alpha): collisions and min TTC of the vehicle under test at
    ``position`` (1 = right behind the head).

    ``collision``: it hit the vehicle ahead or the vehicle behind hit it; ``rear_ended``: the
    latter only; ``cut_short``: its episode ended with a crash ahead of it (censored);
    ``min_ttc``: the smallest TTC of the two pairs it belongs to (its own to the
    vehicle ahead, the one behind to it), NaN where neither closed; ``rear_min_ttc``: the
    second pair's alone (the threat from behind). Rates and the median and 5th percentile of
    the min TTC, with 95 % CIs resampling scenarios.
    """
    out = []
    for (policy, alpha), g in per_rollout.groupby(["policy", "alpha"], dropna=False,
                                                  sort=False):
        ego = g[g["vehicle"] == position].set_index(["scenario", "sample"])
        if ego.empty:
            continue
        rear = g[g["vehicle"] == position + 1].set_index(["scenario", "sample"]).reindex(
            ego.index)
        rear_hit = rear["collided"].fillna(False).to_numpy(bool)
        own_hit = ego["collided"].to_numpy(bool)
        # a crash ahead of it ends its episode too: censored, not safe
        cut_short = ~own_hit & ~np.isfinite(ego["s_final"].to_numpy(np.float64))
        rear_ttc = rear["min_ttc"].to_numpy(np.float64)
        ttc = np.fmin(ego["min_ttc"].to_numpy(np.float64), rear_ttc)
        scenario = ego.index.get_level_values("scenario").to_numpy()
        median = scenario_bootstrap(ttc, scenario, np.median, n_boot=n_boot, seed=seed)
        p05 = scenario_bootstrap(ttc, scenario, lambda x: np.quantile(x, 0.05), n_boot=n_boot,
                                 seed=seed)
        rear_median = scenario_bootstrap(rear_ttc, scenario, np.median, n_boot=n_boot, seed=seed)
        out.append({
            "policy": policy, "alpha": None if np.isnan(alpha) else float(alpha),
            "rollouts": len(ego), "scenarios": int(len(np.unique(scenario))),
            "collision": _rate(own_hit | rear_hit, scenario, n_boot, seed),
            "rear_ended": _rate(rear_hit, scenario, n_boot, seed),
            "cut_short": _rate(cut_short, scenario, n_boot, seed),
            "min_ttc_median": {"value": median[0], "ci": list(median[1:])},
            "min_ttc_p05": {"value": p05[0], "ci": list(p05[1:])},
            "rear_min_ttc_median": {"value": rear_median[0], "ci": list(rear_median[1:])},
        })
    return out
