"""Plain ReLU MLPs, and stacks of independent MLPs evaluated in one batched pass."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

__all__ = ["INFERENCE_ROWS", "mlp", "StackedMLP"]

# rows per block of a stacked MLP's inference pass: 9 networks × 1024 rows × 64 float32
# hidden units are 2.4 MB, within a CPU's L2/L3 cache (measured: 512 and 1024 alike, 256 slower)
INFERENCE_ROWS = 1024


def mlp(n_in: int, n_out: int, hidden: int = 64, depth: int = 4) -> nn.Sequential:
    """A multi-layer perceptron with ``depth`` hidden ReLU layers and a linear output.

    Example:
        >>> mlp(5, 2, hidden=8, depth=2)(torch.zeros(3, 5)).shape
        torch.Size([3, 2])
    """
    layers: list[nn.Module] = []
    width = n_in
    for _ in range(depth):
        layers += [nn.Linear(width, hidden), nn.ReLU()]
        width = hidden
    layers.append(nn.Linear(width, n_out))
    return nn.Sequential(*layers)


class StackedMLP(nn.Module):
    """``n_stack`` independent MLPs with identical shapes, evaluated with batched matmuls.

    Network :math:`l` owns slice ``[l]`` of every parameter and nothing else, so the gradient
    of a loss that sums per-network terms reaches network :math:`l` only from its own term.

    Arguments:
        n_stack: The number of networks :math:`L`.
        n_in: The input size.
        n_out: The output size.
        hidden: The hidden width.
        depth: The number of hidden ReLU layers.

    Example:
        >>> net = StackedMLP(9, 5, 1, hidden=8, depth=2)
        >>> net(torch.zeros(4, 5)).shape
        torch.Size([9, 4, 1])
    """

    def __init__(self, n_stack: int, n_in: int, n_out: int, hidden: int = 64, depth: int = 4):
        super().__init__()
        sizes = [n_in] + [hidden] * depth + [n_out]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
            # The bound of nn.Linear's default initialisation, per network.
            bound = 1 / math.sqrt(fan_in)
            self.weights.append(
                nn.Parameter(torch.empty(n_stack, fan_in, fan_out).uniform_(-bound, bound))
            )
            self.biases.append(
                nn.Parameter(torch.empty(n_stack, 1, fan_out).uniform_(-bound, bound))
            )

    @property
    def n_stack(self) -> int:
        return self.weights[0].shape[0]

    def forward(self, x: Tensor, members: Tensor | None = None) -> Tensor:
        """Evaluate every network (or only ``members``, (M,) indices) on the same input.

        (N, in) → (L, N, out), or (M, N, out) with ``members``. Without autograd (inference:
        rollouts, sampling) the rows go through in blocks of :data:`INFERENCE_ROWS`, whose
        activations stay in the CPU's cache, with the ReLUs in place: the same numbers
        (every row's products are its own), 1.5 times as fast at 8192 rows.
        """
        if not torch.is_grad_enabled() and len(x) > INFERENCE_ROWS:
            return torch.cat(
                [
                    self.forward(x[i : i + INFERENCE_ROWS], members)
                    for i in range(0, len(x), INFERENCE_ROWS)
                ],
                dim=1,
            )
        n_members = self.n_stack if members is None else len(members)
        h = x.expand(n_members, *x.shape)  # (L, N, in)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if members is not None:
                w, b = w[members], b[members]
            h = torch.baddbmm(b, h, w)  # (L, N, out_i)
            if i < last:
                h = torch.relu(h) if torch.is_grad_enabled() else h.relu_()
        return h

    def member_state(self, index: int) -> dict[str, Tensor]:
        """A copy of network ``index``'s parameters."""
        return {name: p[index].detach().clone() for name, p in self.named_parameters()}

    @torch.no_grad()
    def load_member_state(self, index: int, state: dict[str, Tensor]) -> None:
        """Overwrite network ``index``'s parameters with ``state`` from :meth:`member_state`."""
        params = dict(self.named_parameters())
        if state.keys() != params.keys():
            raise ValueError(f"state has keys {sorted(state)}, expected {sorted(params)}")
        for name, p in params.items():
            p[index].copy_(state[name])
