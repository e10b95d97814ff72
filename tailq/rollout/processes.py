"""Persistent driver levels: a stationary AR(1) process in normal scores, and its policy."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from tailq.rollout.dynamics import Observation
from tailq.rollout.policies import model_tensor

__all__ = [
    "InnovationShift",
    "LevelProcess",
    "LevelRecorder",
    "ProcessPolicy",
    "RecordedLevels",
    "normal_scores",
]

# Levels stay inside the open unit interval in float32, where models evaluate them.
LEVEL_EPS = 1e-6


def normal_scores(alpha: np.ndarray) -> np.ndarray:
    """Φ⁻¹ of levels, in float64.

    Example:
        >>> normal_scores(np.array([0.5, 0.975])).round(2)
        array([0.  , 1.96])
    """
    return torch.special.ndtri(torch.as_tensor(alpha, dtype=torch.float64)).numpy()


@dataclass
class InnovationShift:
    """Mean shifts of a :class:`LevelProcess`'s Gaussian innovations (importance sampling).

    Driver i's innovations are drawn from N(μ, 1) instead of N(0, 1): u_0 with ``u0[i]``, η
    with ``eta[i]``, and ε_t with ``eps[i, w]`` in window w = ⌊(t − 1) W / steps⌋ of its steps
    t = 1 … (W windows of equal length). Where ``active[i]`` is False the driver draws
    naturalistically (μ = 0; a defensive mixture's other component), and the shift still
    enters ``log_ratio``.
    """

    u0: np.ndarray  # (A,) shift of u_0
    eta: np.ndarray  # (A,) shift of η
    eps: np.ndarray  # (A, W) shift of ε_t in each window
    steps: int  # the steps the W windows divide
    active: np.ndarray  # (A,) bool, draws shifted


class LevelProcess:
    r"""Each driver's quantile level over time: :math:`\alpha_t = \Phi(c + z_t)`.

    .. math:: z_t = \sqrt{w}\,\eta + \sqrt{1 - w}\,u_t, \quad
              u_t = \rho u_{t-1} + \sqrt{1 - \rho^2}\,\varepsilon_t

    with :math:`u_0, \eta, \varepsilon_t \sim N(0, 1)` independent per driver, :math:`w` the
    ``style`` share (a per-driver constant offset) and :math:`c = \Phi^{-1}(\alpha_c)` the
    centre. :math:`z_t` is stationary N(0, 1), so at :math:`\alpha_c = 0.5` every step's level
    is U(0, 1): ρ = 0 is independent sampling, ρ = 1 a constant random level per driver.
    ρ is per step (at 25 Hz, ρ = 0.9 decorrelates in -dt / ln ρ = 0.38 s).

    Each driver advances when it is next asked for a level, so the engines may step drivers
    in any grouping (all at once, or one rollout at a time).

    With ``shift``, the innovations are drawn from its shifted law, and the process records,
    per driver, exactly what an importance sampler needs, over the innovations that drove it:
    ``log_ratio`` = Σ (μ x − μ²/2), the log density ratio shifted / naturalistic (float64);
    ``log_density`` = Σ log φ(x), their naturalistic log density; the draws of u_0 and η
    (``x_u0``, ``x_eta``); per window the sum and count of the ε draws (``eps_sum``,
    ``eps_count``); and every level asked for, ``history`` (A, steps + 1), NaN where none.

    Example:
        >>> p = LevelProcess(np.full(20000, 0.5), rho=0.9, style=0.0, seed=0)
        >>> z0, z1 = (normal_scores(p.levels(np.arange(20000))) for _ in range(2))
        >>> bool(abs(z0.std() - 1) < 0.02), bool(abs(np.corrcoef(z0, z1)[0, 1] - 0.9) < 0.01)
        (True, True)
    """

    def __init__(
        self,
        centre: np.ndarray,
        rho: float,
        style: float,
        seed: int,
        shift: InnovationShift | None = None,
    ) -> None:
        if not 0.0 <= rho <= 1.0 or not 0.0 <= style <= 1.0:
            raise ValueError(f"rho={rho} and style={style} must lie in [0, 1]")
        n = len(centre)
        self.rng = np.random.default_rng(int(seed))
        self.centre = normal_scores(centre)  # (A,) normal scores
        self.rho, self.style = float(rho), float(style)
        self.shift = shift
        eta = self.rng.standard_normal(n)  # (A,)
        u0 = self.rng.standard_normal(n)  # (A,)
        if shift is not None:
            self.log_ratio, self.log_density = np.zeros(n), np.zeros(n)
            self.x_eta, self.x_u0 = self._draw(eta, shift.eta), self._draw(u0, shift.u0)
            eta, u0 = self.x_eta, self.x_u0
            self.eps_sum, self.eps_count = np.zeros(shift.eps.shape), np.zeros(shift.eps.shape)
            self.history = np.full((n, shift.steps + 1), np.nan)
            self.count = np.zeros(n, dtype=np.int64)
        self.offset = np.sqrt(style) * eta  # (A,) per-driver style
        self.u = u0.copy()  # (A,) stationary start (x_u0 keeps the draw)
        self.started = np.zeros(n, dtype=bool)

    def _draw(self, z: np.ndarray, mu: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """Standard normal draws ``z`` of the drivers ``rows`` (all: None) moved by the shift
        ``mu``, with their log density ratio and naturalistic log density recorded."""
        rows = slice(None) if rows is None else rows
        x = z + np.where(self.shift.active[rows], mu, 0.0)
        self.log_ratio[rows] += mu * x - 0.5 * mu**2
        self.log_density[rows] += -0.5 * x**2 - 0.5 * np.log(2.0 * np.pi)
        return x

    def _shifted(self, rows: np.ndarray, step: np.ndarray, eps: np.ndarray) -> np.ndarray:
        """The ε draws of the stepping drivers moved by their window's shift, recorded."""
        s = self.shift
        moving = rows[step]
        t = self.count[moving]  # (n,) levels already given: this draw is ε_t
        w = np.minimum((t - 1) * s.eps.shape[1] // max(s.steps, 1), s.eps.shape[1] - 1)
        eps = eps.copy()
        eps[step] = self._draw(eps[step], s.eps[moving, w], moving)
        self.eps_sum[moving, w] += eps[step]  # rows are distinct: one draw per driver
        self.eps_count[moving, w] += 1.0
        return eps

    def levels(self, rows: np.ndarray) -> np.ndarray:
        """The next level of each driver in ``rows`` (its first call gives its start)."""
        step = self.started[rows]
        eps = self.rng.standard_normal(len(rows))
        if self.shift is not None:
            eps = self._shifted(rows, step, eps)
        u = self.u[rows]
        self.u[rows] = np.where(step, self.rho * u + np.sqrt(1.0 - self.rho**2) * eps, u)
        self.started[rows] = True
        z = self.centre[rows] + self.offset[rows] + np.sqrt(1.0 - self.style) * self.u[rows]
        alpha = np.clip(torch.special.ndtr(torch.from_numpy(z)).numpy(), LEVEL_EPS, 1.0 - LEVEL_EPS)
        if self.shift is not None:
            self.history[rows, np.minimum(self.count[rows], self.shift.steps)] = alpha
            self.count[rows] += 1
        return alpha


class RecordedLevels:
    """Recorded levels (K, A), step k of driver row a at ``[k, a]``, replayed with
    :class:`LevelProcess`'s interface: each driver advances when it is next asked for a level,
    so a rollout replays in either engine exactly as the process drove it.

    Example:
        >>> r = RecordedLevels(np.array([[0.1, 0.2], [0.3, 0.4]]))
        >>> r.levels(np.array([1])), r.levels(np.array([0, 1]))
        (array([0.2]), array([0.1, 0.4]))
    """

    def __init__(self, levels: np.ndarray) -> None:
        self.recorded = np.asarray(levels, dtype=np.float64)
        if self.recorded.ndim != 2:
            raise ValueError(
                f"recorded levels must be (steps, drivers), got shape {self.recorded.shape}"
            )
        self.step = np.zeros(self.recorded.shape[1], dtype=np.int64)

    def levels(self, rows: np.ndarray) -> np.ndarray:
        """The next recorded level of each driver in ``rows``."""
        k = self.step[rows]
        if (k >= len(self.recorded)).any():
            raise ValueError(
                f"driver row {int(rows[k >= len(self.recorded)][0])} has no"
                f" recorded level at step {len(self.recorded)}"
            )
        u = self.recorded[k, rows]
        bad = ~((u > 0) & (u < 1))
        if bad.any():
            raise ValueError(
                f"recorded level {u[bad][0]} of driver row {int(rows[bad][0])} at"
                f" step {int(k[bad][0])} is not inside (0, 1)"
            )
        self.step[rows] = k + 1
        return u


class LevelRecorder:
    """A level process (anything with ``levels(rows)``) that keeps what it gives: ``recorded``
    (K, A), NaN where a driver was not asked (after its episode ended), for
    :class:`RecordedLevels`.

    Example:
        >>> rec = LevelRecorder(LevelProcess(np.full(2, 0.5), 0.9, 0.0, seed=0), 3, 2)
        >>> first = rec.levels(np.arange(2))
        >>> bool((rec.recorded[0] == first).all()), int(np.isnan(rec.recorded).sum())
        (True, 4)
    """

    def __init__(self, process, steps: int, drivers: int) -> None:
        self.process = process
        self.recorded = np.full((int(steps), int(drivers)), np.nan)
        self.step = np.zeros(drivers, dtype=np.int64)

    def levels(self, rows: np.ndarray) -> np.ndarray:
        u = self.process.levels(rows)
        self.recorded[self.step[rows], rows] = u
        self.step[rows] += 1
        return u


class ProcessPolicy:
    """The model's conditional quantile at each driver's current :class:`LevelProcess` level.

    Levels between a QR run's trained ones are interpolated (``quantiles_at``); the process's
    levels are recorded in ``last_levels`` for inspection.
    """

    def __init__(
        self, model: torch.nn.Module, process: LevelProcess | RecordedLevels, name: str
    ) -> None:
        self.model, self.process, self.name = model, process, name
        self.last_levels = np.empty(0)

    @torch.no_grad()
    def act(self, obs: Observation) -> np.ndarray:
        s = model_tensor(obs.features, self.model)
        self.last_levels = self.process.levels(obs.rows)
        u = torch.as_tensor(self.last_levels, dtype=s.dtype, device=s.device)[:, None]
        u = u.expand(-1, self.model.n_actions)
        a_cond = s.new_zeros(len(s), self.model.n_actions) if self.model.n_actions > 1 else None
        return self.model.quantiles_at(s, u, a_cond)[:, 0].double().cpu().numpy()
