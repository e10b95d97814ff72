"""The dominating-point proposal: the innovations' most likely failure point, by mean paths."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from tailq.risk.proposal import Proposal
from tailq.risk.tuning import Tuned

__all__ = ["cover_masks", "describe", "design_point", "flatten", "prune", "scaled", "unflatten"]

# The directions' spread around the centre, per free coordinate × √(free coordinates): the
# first round's, and its floor (the search keeps exploring a little)
SPREAD = 1.0
SPREAD_FLOOR = 0.02
STEP = 0.1  # finite-difference step of the severity's gradient, in y = √n μ
# a refinement's directions: the centre turned toward the steepest descent by these shares
TURNS = (1.0, 0.5, 0.25, 0.1)


def flatten(p: Proposal) -> np.ndarray:
    """(S, M (2 + W)) the shifts of each scenario as one vector: u_0, η, then ε per window."""
    s_n = p.u0.shape[0]
    return np.concatenate([p.u0, p.eta, p.eps.reshape(s_n, -1)], axis=1)


def unflatten(theta: np.ndarray, m: int, windows: int, defensive: float = 0.0) -> Proposal:
    """The proposal of :func:`flatten`'s vectors (N, M (2 + W)), one row per scenario."""
    n = len(theta)
    return Proposal(
        theta[:, :m].copy(),
        theta[:, m : 2 * m].copy(),
        theta[:, 2 * m :].reshape(n, m, windows).copy(),
        defensive,
    )


def _mask(m: int, windows: int, relevant: dict[str, bool], learned: np.ndarray) -> np.ndarray:
    """(M (2 + W),) the shifts that may move: learned positions, innovations that move levels."""
    u0, eta, eps = (learned & relevant[key] for key in ("u0", "eta", "eps"))  # (M,) each
    return np.concatenate([u0, eta, np.repeat(eps, windows)])


def cover_masks(m: int, windows: int, relevant: dict[str, bool], learned: np.ndarray) -> np.ndarray:
    """(K, M (2 + W)) the free shifts of the covering searches: per learned driver k and
    window j, its ε in windows j and j + 1 (a push that sets in within window j; with its
    u_0 at j = 0, the start), each with its η (a constant offset belongs to every time).
    Searches whose shifts do not move the levels (no relevant innovation), or that repeat
    another's, are left out.

    Example:
        >>> rel = {"u0": True, "eta": False, "eps": True}
        >>> cover_masks(2, 3, rel, np.array([False, True])).astype(int)[:, [1, 7, 8, 9]].tolist()
        [[1, 1, 1, 0], [0, 0, 1, 1], [0, 0, 0, 1]]
    """
    full = _mask(m, windows, relevant, learned).reshape(1, -1)  # (1, P)
    rows = []
    for k in np.flatnonzero(learned):
        for j in range(windows):
            row = np.zeros(full.shape[1], dtype=bool)
            row[[m + k] + ([k] if j == 0 else [])] = True  # η; u_0 with the first window
            row[2 * m + k * windows + j : 2 * m + k * windows + min(j + 2, windows)] = True
            rows.append(row)
    masks = np.array(rows).reshape(-1, full.shape[1]) & full
    # a search that moves no level, or one that only repeats another's, is left out
    moving = masks[:, list(range(m)) + list(range(2 * m, masks.shape[1]))].any(axis=1)
    _, first = np.unique(masks[moving], axis=0, return_index=True)
    return masks[moving][np.sort(first)]


def _counts(m: int, windows: int, steps: int) -> np.ndarray:
    """(M (2 + W),) the innovations each shift moves in a rollout of ``steps`` levels: one
    u_0, one η, and ε_t in window ⌊(t − 1) W / steps⌋ for t = 1 … steps − 1 (at least one,
    so that a window too short for a step stays searchable)."""
    t = np.arange(1, steps)
    per_window = np.bincount(np.minimum((t - 1) * windows // steps, windows - 1), minlength=windows)
    return np.concatenate([np.ones(2 * m), np.tile(np.maximum(per_window, 1), m)]).astype(float)


def _boundary(
    run: Callable, d: np.ndarray, scenario: np.ndarray, top: np.ndarray, bisections: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """Along each direction d (N, P) of shifts, the smallest scale s in (0, top] (N,) whose
    mean-path rollout has the event, by bisection (the scale 0, the naturalistic mode, is
    taken to have none). Returns s, the cost ½‖μ‖² at s d, whether the scale ``top`` had the
    event, the severity there (ranks the others), and the rollouts used."""
    hi = top.copy()
    lo = np.zeros(len(d))
    sev, found, cost = run(hi[:, None] * d, scenario)
    used = len(d)
    for _ in range(bisections):
        rows = np.flatnonzero(found)
        if not len(rows):
            break
        mid = 0.5 * (lo[rows] + hi[rows])
        _, hit, c = run(mid[:, None] * d[rows], scenario[rows])
        used += len(rows)
        hi[rows] = np.where(hit, mid, hi[rows])
        lo[rows] = np.where(hit, lo[rows], mid)
        cost[rows] = np.where(hit, c, cost[rows])
    return hi, cost, found, sev, used


def _unit(v: np.ndarray) -> np.ndarray:
    """``v`` / ‖v‖ over the last axis (0 stays 0)."""
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(norm > 0, norm, 1.0)


def _directions(
    run: Callable, y0: np.ndarray, rows: np.ndarray, mask: np.ndarray, root: np.ndarray
) -> tuple[np.ndarray, int]:
    """(n, len(TURNS), P) unit directions: each point y0 (n, P) turned toward the steepest
    descent of the severity, whose gradient over its row's free shifts ``mask`` (n, P) is
    taken by forward differences just short of the point (the event side of a bisection,
    where a collision may have cut the path); and the mean paths that took."""
    base = 0.97 * y0
    row, coord = np.nonzero(mask)  # one difference per (row, free shift)
    pts = np.concatenate([base, base[row]])  # (n + D, P)
    pts[len(rows) + np.arange(len(row)), coord] += STEP
    sev, _, _ = run(pts / root, np.concatenate([rows, rows[row]]))
    grad = np.zeros_like(y0)
    grad[row, coord] = (sev[len(rows) :] - sev[row]) / STEP
    turns = np.asarray(TURNS)[None, :, None]
    return _unit((1 - turns) * _unit(y0)[:, None] + turns * _unit(-grad)[:, None]), len(pts)


def describe(mask: np.ndarray, m: int, windows: int) -> str:
    """What a search's free shifts (P,) are, per platoon position (0-based, front first).

    Example:
        >>> describe(np.array([0, 1, 0, 0, 0, 0, 0, 1, 1, 0], bool), 2, 3)
        'position 1: u0, eps windows 0-1'
    """
    parts = []
    for k in range(m):
        names = [n for n, i in (("u0", k), ("eta", m + k)) if mask[i]]
        win = np.flatnonzero(mask[2 * m + k * windows : 2 * m + (k + 1) * windows])
        if len(win):
            names.append(
                f"eps windows {win[0]}-{win[-1]}" if len(win) > 1 else f"eps window {win[0]}"
            )
        if names:
            parts.append(f"position {k}: " + ", ".join(names))
    return "; ".join(parts)


def design_point(
    run: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]],
    scenarios: int,
    m: int,
    windows: int,
    steps: int,
    *,
    candidates: int,
    rounds: int,
    bisections: int,
    refine: int,
    elite: float,
    max_shift: float,
    relevant: dict[str, bool],
    learned: np.ndarray,
    start: Proposal,
    seed: int,
    masks: np.ndarray | None = None,
) -> Tuned:
    """Per scenario, the shifts θ of the family of :class:`Proposal` with the smallest cost
    ½‖μ(θ)‖² (over the innovations they drive) whose mean-path rollout has the event: the
    dominating point x* of the failure set in the Gaussian innovations, in the family.

    For a half-space event {a·x ≥ b} of N(0, I) innovations, shifting the mean to x*, the
    point of the boundary nearest the origin, hits the event half the time with weights at
    most e^{-‖x*‖²/2} on it: the relative error per rollout grows only like ‖x*‖^{1/2}
    while p falls like e^{-‖x*‖²/2} (logarithmic efficiency). x* is found by deterministic
    optimisation, not estimated from likelihood-ratio-weighted samples, so it does not
    degenerate in high dimensions as the cross-entropy update does.

    The search is over directions, in the coordinates y = √n μ (n the innovations a shift
    moves) in which the cost is ½‖y‖² and the problem isotropic: each candidate direction
    (unit ‖y‖) gets its smallest event scale by bisection, up to the largest whose shifts
    stay within ``max_shift``, so its cost is that of the nearest event point along it; each
    round draws ``candidates`` directions per scenario around the current centre (the
    first the centre itself), keeps the ``elite`` share (feasible by cost, then the others
    by their severity at the largest scale) and moves the centre and spread to theirs,
    unweighted. Then ``refine`` steps of the Hasofer–Lind–Rackwitz–Fiessler iteration of
    structural reliability, whose fixed point is the nearest point (x* ∝ −∇ severity(x*)):
    the severity's gradient at the best point by forward differences, and bisections along
    the best point's direction turned toward the steepest descent by each of
    :data:`TURNS` (a damped step). The best point ever seen is the result.

    Args:
        run: ``run(theta (N, P), scenario (N,))`` → severity, event, cost (N,) of the
            mean-path rollouts of the shifts ``theta`` (rows of :func:`flatten`).
        scenarios: S.
        m: Vehicles per rollout.
        windows: W.
        steps: Levels per rollout (the innovations per window).
        candidates: Directions per scenario and round.
        rounds: Search rounds.
        bisections: Bisection steps per direction.
        refine: Gradient steps after the rounds.
        elite: Share of a round's candidates its successor is centred on.
        max_shift: The largest |μ|, normal scores.
        relevant: Which innovations move the levels (the others keep 0).
        learned: (M,) bool, positions of learned drivers.
        start: The first round's centre (its direction; e.g. a stressed proposal; zero:
            the first round's directions at random).
        seed: The directions' random stream.
        masks: (S, P) bool, the shifts each row may move (default: every shift of a
            learned driver whose innovation moves the levels; :func:`cover_masks` restricts
            a search to one driver and time).

    Returns:
        The proposal at the design points (the naturalistic law for a scenario with none);
        ``stages`` holds one record per round, ``best`` the lowest severity seen,
        ``events`` the mean-path rollouts with the event.
    """
    rng = np.random.default_rng(seed)
    mask = np.broadcast_to(_mask(m, windows, relevant, learned), (scenarios, m * (2 + windows)))
    if masks is not None:
        mask = mask & masks  # (S, P)
    root = np.sqrt(_counts(m, windows, steps))  # (P,) y = root μ
    p_n = mask.shape[1]
    free = np.maximum(mask.sum(axis=1, keepdims=True), 1)  # (S, 1)
    mean = np.where(mask, flatten(start) * root, 0.0)  # (S, P) in y
    spread = SPREAD / np.sqrt(free) * np.ones((scenarios, p_n))
    best_theta, best_cost = np.zeros((scenarios, p_n)), np.full(scenarios, np.inf)
    tuned = Tuned(Proposal.naturalistic(scenarios, m, windows), 0)
    scenario = np.repeat(np.arange(scenarios), candidates)  # (S C,)
    keep = max(1, int(np.ceil(elite * candidates)))
    for r in range(rounds):
        noise = rng.standard_normal((scenarios, candidates, p_n))
        noise[:, 0] = 0.0  # the current centre itself
        y = np.where(mask[:, None], mean[:, None] + spread[:, None] * noise, 0.0)  # (S, C, P)
        y = _unit(y).reshape(-1, p_n)
        d = y / root  # (S C, P) shifts per unit of ‖y‖
        top = max_shift / np.maximum(np.abs(d).max(axis=1), 1e-12)  # (S C,)
        s, cost, found, sev, used = _boundary(run, d, scenario, top, bisections)
        tuned.rollouts += used
        tuned.events += int(found.sum())
        tuned.best = min(tuned.best, float(sev.min()))
        cost = np.where(found, cost, np.inf).reshape(scenarios, candidates)
        theta = (s[:, None] * d).reshape(scenarios, candidates, p_n)
        order = np.lexsort(
            (
                np.where(found, cost.ravel(), sev).reshape(scenarios, -1),
                ~found.reshape(scenarios, -1),
            )
        )  # (S, C) feasible first, by cost; then by severity
        best = order[:, :keep]
        chosen = np.take_along_axis(y.reshape(scenarios, candidates, p_n), best[..., None], 1)
        mean = chosen.mean(axis=1)
        spread = np.maximum(chosen.std(axis=1), SPREAD_FLOOR / np.sqrt(free))  # (S, P)
        first = order[:, 0]
        better = cost[np.arange(scenarios), first] < best_cost
        best_cost = np.where(better, cost[np.arange(scenarios), first], best_cost)
        best_theta = np.where(better[:, None], theta[np.arange(scenarios), first], best_theta)
        tuned.stages.append(
            {
                "stage": r,
                "rollouts": used,
                "feasible_share": float(found.mean()),
                "cost_median": float(np.median(best_cost)),
                "scenarios_at_event": int(np.isfinite(best_cost).sum()),
            }
        )
    for r in range(refine):
        rows = np.flatnonzero(np.isfinite(best_cost))
        if not len(rows):
            break
        y0 = best_theta[rows] * root  # (n, P)
        turned, diffs = _directions(run, y0, rows, mask[rows], root)  # (n, T, P)
        tuned.rollouts += diffs
        d = (turned / root).reshape(-1, p_n)
        scen = np.repeat(rows, len(TURNS))
        top = max_shift / np.maximum(np.abs(d).max(axis=1), 1e-12)
        s, cost, found, sev, used = _boundary(run, d, scen, top, bisections)
        tuned.rollouts += used
        tuned.events += int(found.sum())
        cost = np.where(found, cost, np.inf).reshape(len(rows), len(TURNS))
        pick = cost.argmin(axis=1)
        new = cost[np.arange(len(rows)), pick]
        theta = (s[:, None] * d).reshape(len(rows), len(TURNS), p_n)[np.arange(len(rows)), pick]
        better = new < best_cost[rows]
        best_cost[rows] = np.where(better, new, best_cost[rows])
        best_theta[rows] = np.where(better[:, None], theta, best_theta[rows])
        tuned.stages.append(
            {
                "stage": rounds + r,
                "rollouts": used + diffs,
                "feasible_share": float(found.mean()),
                "cost_median": float(np.median(best_cost)),
                "scenarios_at_event": int(np.isfinite(best_cost).sum()),
            }
        )
    tuned.proposal = unflatten(best_theta, m, windows)
    tuned.cost = best_cost.tolist()
    return tuned


def prune(theta: np.ndarray, cost: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """The mixture's components (S, C, P) with each scenario's points costlier than its
    cheapest by more than ``margin`` nats (or with no event point) replaced by the cheapest:
    the event near such a point is e^-margin less likely than at the cheapest, and the share
    of rollouts it would take is worth more there. Any components give exact weights; this
    only places the shares. Returns the components and which were kept (S, C).

    Example:
        >>> th = np.arange(3.0).reshape(1, 3, 1)
        >>> out, kept = prune(th, np.array([[5.0, 2.0, np.inf]]), 4.0)
        >>> out.ravel().tolist(), kept.tolist()
        ([0.0, 1.0, 1.0], [[True, True, False]])
    """
    best = np.argmin(cost, axis=1)  # (S,)
    low = cost[np.arange(len(cost)), best]  # (S,)
    kept = np.isfinite(cost) & (cost <= low[:, None] + margin)
    cheapest = theta[np.arange(len(theta)), best][:, None]  # (S, 1, P)
    return np.where(kept[..., None], theta, cheapest), kept


def scaled(theta: np.ndarray, scales: list[float]) -> np.ndarray:
    """(S, C L, P) every component (S, C, P) at each of the L scales (point c's copies at
    rows c L … c L + L − 1). The design point is the nearest event point of the *mean
    path*; with the innovations' noise the event is reached along the same direction at a
    smaller shift too, with larger weights: shrunken copies put rollouts there.

    Example:
        >>> scaled(np.array([[[2.0], [4.0]]]), [0.5, 1.0]).ravel().tolist()
        [1.0, 2.0, 2.0, 4.0]
    """
    s_n, c_n, p_n = theta.shape
    return (theta[:, :, None] * np.asarray(scales)[None, None, :, None]).reshape(s_n, -1, p_n)
