"""The conditional tail's network: GPD parameters of a state, their likelihood and their fit."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from tailq.models.tails import XI_RANGE, log_shape_prior

__all__ = ["HIDDEN", "PATIENCE", "TailNet", "gpd_nll", "log_survival", "train_net"]

HIDDEN = 16  # units of the tail network's two hidden layers
STEPS, PATIENCE, LR, WEIGHT_DECAY = 400, 20, 2e-2, 1e-4  # full-batch Adam on the exceedances


class TailNet(nn.Module):
    r"""One tail's GPD parameters at a state: :math:`(\tilde s, \tilde q) \mapsto
    (\sigma(s), \xi(s))`, with :math:`\tilde q` the base's threshold quantile, both
    standardised by the fit rows' ``mean`` / ``std``.

    Raw outputs :math:`r = c + g(\tilde s, \tilde q)` (:math:`g` an MLP, 2 hidden layers of
    :data:`HIDDEN`, its output layer zero at the start so that the net starts at the constant
    fit :math:`c`); a part that is not ``state`` keeps :math:`c` alone. Shape
    :math:`\xi = \xi_0 + (\xi_1 - \xi_0)\,\mathrm{sigmoid}(r_1)` in ``xi_range``
    (``XI_RANGE``; ``PRIOR_RANGE`` for a fit under the shape prior). Scale, with
    the base's local spread :math:`d(s)`: ``scale="state"`` puts the orthogonal parameter
    :math:`\nu = \sigma(1 + \xi) = d(s)\,e^{r_0}` (Pasche & Engelke 2024: the Fisher
    information of :math:`(\nu, \xi)` is diagonal, so the two train without fighting),
    ``"spread"`` keeps :math:`\sigma = d(s)\,e^{c_0}` (today's scale).
    """

    def __init__(
        self,
        n_in: int,
        shape: str,
        scale: str,
        hidden: int = HIDDEN,
        xi_range: Sequence[float] = XI_RANGE,
    ) -> None:
        super().__init__()
        self.shape, self.scale, self.hidden = shape, scale, int(hidden)
        self.xi_range = (float(xi_range[0]), float(xi_range[1]))
        self.register_buffer("mean", torch.zeros(n_in))
        self.register_buffer("std", torch.ones(n_in))
        self.const = nn.Parameter(torch.zeros(2))  # raw (log nu or log beta, xi)
        self.net = nn.Sequential(
            nn.Linear(n_in, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, 2),
        )
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)
        # which raw outputs the network moves: (scale, shape)
        self.register_buffer(
            "mask", torch.tensor([float(scale == "state"), float(shape == "state")])
        )

    def start_at(self, xi: float, beta: float) -> None:
        """Set the constants to a constant GPD(xi, beta d(s)) (the network adds 0 at the start)."""
        lo, hi = self.xi_range
        frac = min(max((xi - lo) / (hi - lo), 1e-4), 1 - 1e-4)
        log_scale = math.log(beta * (1 + xi)) if self.scale == "state" else math.log(beta)
        with torch.no_grad():
            self.const.copy_(torch.tensor([log_scale, math.log(frac / (1 - frac))]))

    def inputs(self, s: Tensor, threshold: Tensor) -> Tensor:
        """The network's standardised inputs (n, F + 1)."""
        x = torch.cat([s, threshold[:, None]], dim=1).to(self.mean.dtype)
        return (x - self.mean) / self.std

    def forward(self, s: Tensor, threshold: Tensor, spread: Tensor) -> tuple[Tensor, Tensor]:
        """Scale (n,) and shape (n,) at states ``s`` (n, F), thresholds (n,), spreads (n,)."""
        return self.from_inputs(self.inputs(s, threshold), spread)

    def from_inputs(self, x: Tensor, spread: Tensor) -> tuple[Tensor, Tensor]:
        """Scale (n,) and shape (n,) from standardised inputs ``x`` (n, F + 1)."""
        raw = self.const + self.mask * self.net(x)  # (n, 2)
        lo, hi = self.xi_range
        xi = lo + (hi - lo) * torch.sigmoid(raw[:, 1])
        factor = torch.exp(raw[:, 0])
        d = spread.clamp_min(0).to(factor.dtype)
        sigma = d * factor / (1 + xi) if self.scale == "state" else d * factor
        return sigma, xi

    def to_json(self) -> dict:
        """The weights as nested lists (JSON: ``summary.json`` holds the whole fit)."""
        return {
            "hidden": self.hidden,
            "shape": self.shape,
            "scale": self.scale,
            "xi_range": list(self.xi_range),
            "state_dict": {
                k: v.detach().double().cpu().tolist() for k, v in self.state_dict().items()
            },
        }

    @classmethod
    def from_json(cls, params: dict) -> TailNet:
        """The net :meth:`to_json` wrote (ValueError on anything else)."""
        try:
            state = {
                k: torch.tensor(v, dtype=torch.float64) for k, v in params["state_dict"].items()
            }
            net = cls(
                len(state["mean"]),
                str(params["shape"]),
                str(params["scale"]),
                int(params["hidden"]),
                params.get("xi_range", XI_RANGE),  # runs before the prior: XI_RANGE
            ).double()
            net.load_state_dict(state)
        except (KeyError, TypeError, ValueError, RuntimeError) as err:
            raise ValueError(f"not a tail network ({type(err).__name__}: {err})") from None
        return net


def gpd_nll(z: Tensor, sigma: Tensor, xi: Tensor) -> Tensor:
    r"""GPD negative log-likelihood (n,) of exceedances ``z`` > 0:
    :math:`\log\sigma + (1 + 1/\xi)\log(1 + \xi z/\sigma)` (:math:`\log\sigma + z/\sigma` at
    :math:`\xi = 0`), :math:`+\infty` outside the support.

    Example:
        >>> gpd_nll(torch.tensor([1.0]), torch.tensor([1.0]), torch.tensor([0.0]))
        tensor([1.])
    """
    small = xi.abs() < 1e-6
    safe = torch.where(small, torch.ones_like(xi), xi)
    t = 1 + safe * z / sigma
    body = torch.where(small, z / sigma, (1 + 1 / safe) * torch.log(t.clamp_min(1e-300)))
    return torch.where(small | (t > 0), torch.log(sigma) + body, torch.full_like(z, math.inf))


def log_survival(z: Tensor, sigma: Tensor, xi: Tensor) -> Tensor:
    """log P(Z > z) (n,) of a GPD, -inf past a finite endpoint."""
    small = xi.abs() < 1e-6
    safe = torch.where(small, torch.ones_like(xi), xi)
    t = 1 + safe * z / sigma
    return torch.where(
        small,
        -z / sigma,
        torch.where(t > 0, -torch.log(t.clamp_min(1e-300)) / safe, torch.full_like(z, -math.inf)),
    )


def train_net(net: TailNet, fit: tuple, stop: tuple, prior: bool) -> dict:
    """Full-batch Adam on the fit part's NLL, keeping the state of the best early-stop NLL
    (the start, the constant fit, included). With ``prior``, the fit part's loss adds
    :func:`~tailq.models.tails.log_shape_prior` of the shapes averaged over its rows, once
    (the generalized MLE of a constant shape, as :func:`fit_gpd` with ``prior``)."""
    fit, stop = (
        (net.inputs(s, t), d.to(net.mean.dtype), z.to(net.mean.dtype)) for s, t, d, z in (fit, stop)
    )  # the inputs once: the steps are the cost

    def mean_nll(part: tuple, penalised: bool = False) -> Tensor:
        x, d, z = part
        sigma, xi = net.from_inputs(x, d)
        value = gpd_nll(z, sigma, xi).mean()
        return value - log_shape_prior(xi).mean() / len(z) if penalised else value

    opt = torch.optim.Adam(net.parameters(), lr=LR, weight_decay=WEIGHT_DECAY)
    with torch.no_grad():
        best = float(mean_nll(stop))
    state, bad, steps = {k: v.clone() for k, v in net.state_dict().items()}, 0, 0
    while steps < STEPS:
        steps += 1
        opt.zero_grad()
        loss = mean_nll(fit, prior)
        if not torch.isfinite(loss):
            break
        loss.backward()
        opt.step()
        with torch.no_grad():
            value = float(mean_nll(stop))
        if value < best - 1e-7:
            best, bad = value, 0
            state = {k: v.clone() for k, v in net.state_dict().items()}
        else:
            bad += 1
            if bad >= PATIENCE:
                break
    net.load_state_dict(state)
    return {"stop_nll": best, "steps": steps}
