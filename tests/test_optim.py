"""Optimisers and schedules: QR's stacked levels each train as they would alone; one-cycle."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from conftest import compose

from tailq.models import Normalizer, build_model, load_model
from tailq.optim import LevelAdam, LevelPlateau, OneCycle
from tailq.train import fit


def test_one_level_is_plain_adam():
    torch.manual_seed(0)
    w0 = torch.randn(1, 5, 3)
    ours, ref = torch.nn.Parameter(w0.clone()), torch.nn.Parameter(w0[0].clone())
    opt_ours = LevelAdam([ours], 1, lr=1e-2, weight_decay=0.01)
    opt_ref = torch.optim.Adam([ref], lr=1e-2, weight_decay=0.01)
    for _ in range(300):
        g = torch.randn(5, 3)
        ours.grad, ref.grad = g[None].clone(), g.clone()
        opt_ours.step()
        opt_ref.step()
    assert torch.allclose(ours[0], ref, atol=1e-6)


def test_an_inactive_level_keeps_its_parameters_and_moments():
    w = torch.nn.Parameter(torch.zeros(3, 2))
    opt = LevelAdam([w], 3, lr=0.1)
    w.grad = torch.ones(3, 2)
    opt.step()
    before = w.detach().clone(), opt.state[w]["exp_avg"].clone()
    opt.set_active([True, False, True])
    w.grad = torch.ones(3, 2)
    opt.step()
    assert torch.equal(w.detach()[1], before[0][1])  # no drift on momentum
    assert torch.equal(opt.state[w]["exp_avg"][1], before[1][1])
    assert not torch.equal(w.detach()[0], before[0][0])
    assert opt.state[w]["step"].tolist() == [2.0, 1.0, 2.0]


def test_the_plateau_schedule_of_a_level_is_torch_s():
    losses = [1.0, 0.9, 0.95, 0.91, 0.92, 0.93, 0.5, 0.6, 0.7, 0.8, 0.9]
    ref_param = torch.nn.Parameter(torch.zeros(1))
    ref_opt = torch.optim.SGD([ref_param], lr=1.0)
    ref = torch.optim.lr_scheduler.ReduceLROnPlateau(ref_opt, factor=0.5, patience=1)
    opt = LevelAdam([torch.nn.Parameter(torch.zeros(2, 1))], 2, lr=1.0)
    ours = LevelPlateau(opt, factor=0.5, patience=1)
    for loss in losses:
        ref.step(loss)
        ours.step([loss, 0.0])
        assert opt.level_lr[0] == ref_opt.param_groups[0]["lr"]
    assert opt.level_lr[1] < 1.0  # a flat loss is a plateau too


def _data(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A noisy median, learnt in an epoch (a constant), whose loss dominates the sum, and a 2%
    tail that takes many (it moves with the first feature): the median plateaus first."""
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(n, 5, generator=g)
    rare = torch.rand(n, generator=g) < 0.05
    a = torch.where(rare, -2.0 - 1.5 * s[:, 0], 1.0 * torch.randn(n, generator=g))
    return s, a[:, None]


def _qr(levels: list[float]) -> torch.nn.Module:
    norm = Normalizer([0.0] * 5, [1.0] * 5, [0.0], [1.0])
    return build_model("qr", 5, 1, norm, levels=levels, hidden=16, depth=2)


@pytest.mark.parametrize("schedule", ["plateau", "onecycle"])
def test_a_stacked_level_trains_as_it_would_alone(schedule: str, tmp_path: Path):
    """The tail level next to the median must follow its own schedule: with one schedule on
    the summed validation losses, the median's plateau would cut the tail's rate too."""
    train, val = _data(4000, 0), _data(1000, 1)
    tcfg = compose("train", ["trainer.epochs=12", "trainer.batch_size=256", "trainer.lr=3e-3",
                             "trainer.lr_patience=0", "trainer.patience=50",
                             f"trainer.schedule={schedule}"]).trainer
    torch.manual_seed(0)
    stacked = _qr([0.02, 0.5])
    alone = _qr([0.02])
    alone.load_level_state(0, stacked.level_state(0))
    (tmp_path / "stacked").mkdir()
    (tmp_path / "alone").mkdir()
    s1 = fit(stacked, train, val, tcfg, tmp_path / "stacked", show_progress=False)
    s2 = fit(alone, train, val, tcfg, tmp_path / "alone", show_progress=False)
    assert s1["best_epoch"][0] == s2["best_epoch"][0]
    got = load_model(tmp_path / "stacked" / "model.pt").level_state(0)
    want = load_model(tmp_path / "alone" / "model.pt").level_state(0)
    for name in want:
        assert torch.allclose(got[name], want[name], atol=1e-5), name


def test_one_cycle_warms_up_then_decays_to_its_final_rate():
    opt = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=0.01)
    cycle = OneCycle(opt, total_steps=101, warmup=0.1, start=0.04, final=0.01)
    rates = [opt.param_groups[0]["lr"]]
    for _ in range(100):
        cycle.step()
        rates.append(opt.param_groups[0]["lr"])
    assert rates[0] == pytest.approx(4e-4) and max(rates) == pytest.approx(0.01)
    assert rates.index(max(rates)) == 10  # the end of the warm-up
    assert all(b > a for a, b in zip(rates[:10], rates[1:11], strict=True))  # rising
    assert all(b < a for a, b in zip(rates[10:], rates[11:], strict=False))  # then falling
    assert rates[-1] == pytest.approx(1e-4)
    assert rates[55] == pytest.approx(0.01 * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi / 2))))


def test_one_cycle_scales_every_level_and_resumes_where_it_stopped():
    def make() -> tuple[LevelAdam, OneCycle]:
        opt = LevelAdam([torch.nn.Parameter(torch.zeros(3, 1))], 3, lr=0.1)
        return opt, OneCycle(opt, total_steps=20)

    opt, cycle = make()
    for _ in range(7):
        cycle.step()
    assert len(set(opt.level_lr)) == 1 and opt.level_lr[0] == pytest.approx(0.1 * cycle.factor(7))
    opt2, cycle2 = make()
    cycle2.load_state_dict(cycle.state_dict())
    assert opt2.level_lr == opt.level_lr
    cycle2.rescale(0.5)  # a resumed run with half the lr: the rest of the cycle at half
    cycle2.step()
    cycle.step()
    assert opt2.level_lr[0] == pytest.approx(0.5 * opt.level_lr[0])
