"""The proposal: mean shifts of the drivers' innovations, per scenario and position, and the
exact importance weights of the rollouts they drive."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tailq.rollout.processes import InnovationShift

__all__ = ["Proposal", "component_log_ratios", "log_weights", "mixture_log_weights"]


@dataclass
class Proposal:
    """Shifts of the innovations of the driver at each platoon position of each scenario.

    The time profile of ε_t's shift is piecewise constant over W windows of the rollout: a
    scenario's danger comes at its own moments (the logged head brakes, a gap closes), and a
    few windows let the cross-entropy stages put the push there, while M (W + 2) numbers per
    scenario stay few enough to estimate from a stage's elite rollouts. Zero everywhere is
    the naturalistic law; positions without a learned driver (the vehicle under test) keep
    zero. ``defensive`` is the share λ of rollouts drawn naturalistically. With
    ``components`` J > 1 the rows are J shifts per scenario (scenario s's j-th at row
    s J + j), mixed with equal shares: several design points of one scenario.
    """

    u0: np.ndarray  # (S J, M)
    eta: np.ndarray  # (S J, M)
    eps: np.ndarray  # (S J, M, W)
    defensive: float = 0.0
    components: int = 1

    @classmethod
    def naturalistic(cls, scenarios: int, m: int, windows: int) -> Proposal:
        """No shift: every innovation N(0, 1)."""
        return cls(
            np.zeros((scenarios, m)), np.zeros((scenarios, m)), np.zeros((scenarios, m, windows))
        )

    @classmethod
    def stressed(
        cls,
        scenarios: int,
        m: int,
        windows: int,
        delta: float,
        rho: float,
        style: float,
        learned: np.ndarray,
    ) -> Proposal:
        """Every learned driver's level moved by ``delta`` in normal scores at every step, the
        stationary way: z_t = √w η + √(1 − w) u_t has mean δ when η has mean δ √w, u_0 mean
        δ √(1 − w), and ε_t mean δ √(1 − w) (1 − ρ) / √(1 − ρ²) (which keeps u_t's mean at
        u_0's; none at ρ = 1, where ε_t does not move the levels).

        Example:
            >>> p = Proposal.stressed(1, 2, 3, -1.0, 0.6, 0.0, np.array([True, False]))
            >>> p.u0.tolist(), p.eps[0, 0].round(3).tolist(), p.eps[0, 1].tolist()
            ([[-1.0, 0.0]], [-0.5, -0.5, -0.5], [0.0, 0.0, 0.0])
        """
        mask = np.broadcast_to(learned, (scenarios, m))  # the vehicle under test keeps 0
        u = delta * np.sqrt(1.0 - style)
        eps = u * (1.0 - rho) / np.sqrt(1.0 - rho**2) if rho < 1 else 0.0
        return cls(
            np.where(mask, u, 0.0),
            np.where(mask, delta * np.sqrt(style), 0.0),
            np.repeat(np.where(mask, eps, 0.0)[:, :, None], windows, axis=2),
        )

    def shift(self, scenario: np.ndarray, steps: int, rng: np.random.Generator) -> InnovationShift:
        """The shifts of the R M drivers of rollouts of ``scenario`` (R,) (driver r M + j at
        position j), each rollout in the shifted law with probability 1 − λ (then in one of
        its scenario's J components, uniformly)."""
        m = self.u0.shape[1]
        active = rng.random(len(scenario)) >= self.defensive  # (R,)
        if self.components > 1:
            scenario = scenario * self.components + rng.integers(self.components, size=len(active))
        return InnovationShift(
            u0=self.u0[scenario].ravel(),
            eta=self.eta[scenario].ravel(),
            eps=self.eps[scenario].reshape(len(scenario) * m, -1),
            steps=steps,
            active=np.repeat(active, m),
        )

    def to_dict(self) -> dict:
        return {
            "u0": self.u0.tolist(),
            "eta": self.eta.tolist(),
            "eps": self.eps.tolist(),
            "defensive": self.defensive,
            "components": self.components,
        }

    @classmethod
    def from_dict(cls, d: dict) -> Proposal:
        return cls(
            np.asarray(d["u0"], np.float64),
            np.asarray(d["eta"], np.float64),
            np.asarray(d["eps"], np.float64),
            float(d["defensive"]),
            int(d["components"]),
        )


def log_weights(log_ratio: np.ndarray, m: int, defensive: float) -> np.ndarray:
    """Log importance weights (R,) log p/q of R rollouts from their drivers' ``log_ratio``
    (R M,) = Σ (μ x − μ²/2), the log density ratio of the shifted law to the naturalistic p.

    With the defensive mixture q = λ p + (1 − λ) q_μ the weight is 1 / (λ + (1 − λ) e^S), S the
    rollout's summed log ratio, so it never exceeds 1 / λ.

    Example:
        >>> log_weights(np.array([0.5, -0.2]), 2, 0.0).round(6).tolist()
        [-0.3]
        >>> np.exp(log_weights(np.array([-50.0, 50.0]), 1, 0.25)).round(6).tolist()
        [4.0, 0.0]
    """
    s = log_ratio.reshape(-1, m).sum(axis=1)  # (R,)
    if defensive <= 0.0:
        return -s
    return -np.logaddexp(np.log(defensive), np.log1p(-defensive) + s)


def component_log_ratios(
    proposal: Proposal,
    scenario: np.ndarray,
    learned: np.ndarray,
    x_u0: np.ndarray,
    x_eta: np.ndarray,
    eps_sum: np.ndarray,
    eps_count: np.ndarray,
) -> np.ndarray:
    """(R, J) log q_j/p of each rollout under each of the J components of its scenario, from
    the innovations' sufficient statistics: S_j = Σ (μ_j x − μ_j²/2) over the u_0, η (R, M)
    and the ε draws of each window (sums and counts (R, M, W)) of the learned positions (M,)."""
    j = proposal.components
    rows = scenario[:, None] * j + np.arange(j)  # (R, J)
    on = learned[None, None, :]  # (1, 1, M)
    u0, eta = proposal.u0[rows] * on, proposal.eta[rows] * on  # (R, J, M)
    eps = proposal.eps[rows] * on[..., None]  # (R, J, M, W)
    return (
        (u0 * x_u0[:, None] - 0.5 * u0**2).sum(axis=2)
        + (eta * x_eta[:, None] - 0.5 * eta**2).sum(axis=2)
        + (eps * eps_sum[:, None] - 0.5 * eps_count[:, None] * eps**2).sum(axis=(2, 3))
    )


def mixture_log_weights(
    proposal: Proposal,
    scenario: np.ndarray,
    learned: np.ndarray,
    x_u0: np.ndarray,
    x_eta: np.ndarray,
    eps_sum: np.ndarray,
    eps_count: np.ndarray,
) -> np.ndarray:
    """Log importance weights (R,) log p/q under the mixture q = λ p + (1 − λ) Σ_j q_j / J of
    the J components of each rollout's scenario (the balance heuristic: every component's
    density in every weight), in log-sum-exp from :func:`component_log_ratios`.

    Example:
        >>> p = Proposal(np.array([[1.0], [-1.0]]), np.zeros((2, 1)), np.zeros((2, 1, 1)), 0.0, 2)
        >>> one, none = np.ones((1, 1)), np.zeros((1, 1, 1))  # u_0 = η = 1, no ε drawn
        >>> w = mixture_log_weights(p, np.array([0]), np.array([True]), one, one, none, none)
        >>> bool(np.isclose(w[0], -np.log((np.exp(0.5) + np.exp(-1.5)) / 2)))
        True
    """
    s = component_log_ratios(proposal, scenario, learned, x_u0, x_eta, eps_sum, eps_count)
    mixed = np.logaddexp.reduce(s, axis=1) - np.log(proposal.components)  # (R,)
    if proposal.defensive <= 0.0:
        return -mixed
    return -np.logaddexp(np.log(proposal.defensive), np.log1p(-proposal.defensive) + mixed)
