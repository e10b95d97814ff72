"""A risk study's stages: the proposal's tuning (design search, covering searches, cross-entropy,
mixture refits), the final stage's shards and plain Monte Carlo."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
from omegaconf import DictConfig

from tailq.errors import TailqError
from tailq.risk.design import (
    cover_masks,
    describe,
    design_point,
    flatten,
    prune,
    scaled,
    unflatten,
)
from tailq.risk.proposal import Proposal
from tailq.risk.sampler import Batch, Platoon, failure_frame, seed_of, simulate
from tailq.risk.shards import SAMPLE_COLUMNS, top_failures
from tailq.risk.tuning import Tuned, cross_entropy, mixture_update
from tailq.rollout.scenarios import Scenarios

__all__ = ["Study", "check_tuned", "concat", "relevant"]

# stream keys of seed_of: the CE stages, the final stage's shards, plain Monte Carlo, the
# design search's directions, the refit stages
_CE, _FINAL, _PLAIN, _DESIGN, _REFIT = 0, 1, 2, 3, 4


def relevant(rho: float, style: float) -> dict[str, bool]:
    """Which innovations move the levels: η only with a style share, u_0 and ε_t only with
    an AR part, ε_t only if ρ < 1."""
    return {"eta": style > 0, "u0": style < 1, "eps": style < 1 and rho < 1}


def concat(batches: list[Batch]) -> Batch:
    """One batch of several (the trajectories and levels dropped: tuning needs neither)."""
    first = batches[0]
    return Batch(
        **{
            k: np.concatenate([getattr(b, k) for b in batches])
            for k in (
                "scenario",
                "log_w",
                "severity",
                "event",
                "log_density",
                "x_u0",
                "x_eta",
                "eps_sum",
                "eps_count",
            )
        },
        levels=np.empty(0),
        rollouts=None,
        event_level=first.event_level,
    )


class Study:
    """One risk study's scenarios, platoon and settings, and the stages it runs."""

    def __init__(
        self, cfg: DictConfig, sc: Scenarios, platoon: Platoon, trained: tuple[float, float]
    ) -> None:
        self.cfg, self.k, self.sc, self.platoon, self.trained = cfg, cfg.risk, sc, platoon, trained
        self.bar = None

    def _batches(self, proposal: Proposal, per_scenario: int, key: tuple[int, ...]):
        """Batches of ``per_scenario`` rollouts of every scenario (scenario-major), each from
        its own seeded stream; yields (batch index, rank within the scenario, batch)."""
        s_n = self.sc.count
        scenario = np.repeat(np.arange(s_n), per_scenario)
        rank = np.tile(np.arange(per_scenario), s_n)
        size = int(self.k.batch)
        for b, start in enumerate(range(0, len(scenario), size)):
            rows = slice(start, start + size)
            batch = simulate(
                self.sc,
                self.platoon,
                proposal,
                scenario[rows],
                seed_of(int(self.k.seed), *key, b),
                str(self.k.event),
                self.k.threshold,
            )
            if self.bar is not None:
                self.bar.advance(len(batch.scenario))
            yield b, rank[rows], batch

    def tune(self) -> Tuned:
        """The proposal by ``risk.method``: the design search or the cross-entropy stages."""
        k, pl = self.k, self.platoon
        start = Proposal.stressed(
            self.sc.count, pl.m, int(k.windows), float(k.start), pl.rho, pl.style, pl.learned
        )
        common = {
            "elite": float(k.elite),
            "max_shift": float(k.max_shift),
            "relevant": relevant(pl.rho, pl.style),
            "learned": pl.learned,
            "start": start,
        }
        if k.method == "design":
            return self._design(common)

        def stage(proposal: Proposal, i: int) -> Batch:
            return concat([b for _, _, b in self._batches(proposal, int(k.ce_rollouts), (_CE, i))])

        return cross_entropy(
            stage,
            self.sc.count,
            pl.m,
            int(k.windows),
            stages=int(k.stages),
            smoothing=float(k.smoothing),
            pooled=bool(k.pool),
            **common,
        )

    def _search(self, common: dict, per: int, masks, key: tuple[int, ...], **settings) -> Tuned:
        """``per`` design searches per scenario (rows s ``per`` + i), one batched search."""
        start = common["start"]
        return design_point(
            lambda theta, rows: self._mean_paths(theta, rows // per),
            self.sc.count * per,
            self.platoon.m,
            int(self.k.windows),
            self.sc.steps,
            bisections=int(self.k.design_bisections),
            seed=seed_of(int(self.k.seed), *key),
            masks=masks,
            **settings,
            **common
            | {
                "start": Proposal(
                    *(np.repeat(a, per, axis=0) for a in (start.u0, start.eta, start.eps))
                )
            },
        )

    def _design(self, common: dict) -> Tuned:
        """The design points (``risk.design_points`` J independent searches per scenario)
        and, with ``risk.cover``, the covering searches (per learned driver and time, on a
        few shifts each): the final stage's mixture components, the costly ones pruned."""
        k, pl = self.k, self.platoon
        j, s_n, w = int(k.design_points), self.sc.count, int(k.windows)
        tuned = self._search(
            common,
            j,
            None,
            (_DESIGN,),
            candidates=int(k.design_candidates),
            rounds=int(k.design_rounds),
            refine=int(k.design_refine),
        )
        cost = np.reshape(tuned.cost, (s_n, j))
        tuned.cost = cost.tolist()
        theta = flatten(tuned.proposal).reshape(s_n, j, -1)  # (S, J, P)
        if k.cover:
            cover = self._cover(common)
            c_n = len(cover.cover["searches"])
            theta = np.concatenate([theta, flatten(cover.proposal).reshape(s_n, c_n, -1)], axis=1)
            costs = np.concatenate([cost, np.reshape(cover.cost, (s_n, c_n))], axis=1)
            theta, kept = prune(theta, costs, float(k.cover_margin))  # (S, J + K, P)
            tuned.rollouts += cover.rollouts
            tuned.events += cover.events
            tuned.best = min(tuned.best, cover.best)
            tuned.stages += [{**st, "search": "cover"} for st in cover.stages]
            tuned.cover = {
                **cover.cover,
                "cost": costs[:, j:].tolist(),
                "kept": kept.tolist(),
                "components_kept": kept.sum(axis=1).tolist(),
            }
        theta = scaled(theta, [float(x) for x in k.scales])  # (S, C L, P)
        tuned.proposal = unflatten(theta.reshape(-1, theta.shape[2]), pl.m, w)
        tuned.proposal.components = theta.shape[1]
        for i in range(int(k.refit_stages) if int(k.refit) else 0):
            self._refit(tuned, common, i)
        return tuned

    def _refit(self, tuned: Tuned, common: dict, stage: int) -> None:
        """One refit stage: ``risk.refit`` rollouts per scenario from the mixture (with the
        final stage's defensive share), each component moved by :func:`mixture_update`."""
        k = self.k
        mix = dataclasses.replace(tuned.proposal, defensive=float(k.defensive))
        batch = concat([b for _, _, b in self._batches(mix, int(k.refit), (_REFIT, stage))])
        new, ess = mixture_update(
            mix,
            batch,
            common["relevant"],
            self.platoon.learned,
            float(k.max_shift),
            float(k.refit_min_ess),
        )
        new.defensive = 0.0
        tuned.proposal = new
        tuned.rollouts += len(batch.scenario)
        tuned.events += int(batch.event.sum())
        tuned.stages.append(
            {
                "stage": len(tuned.stages),
                "search": "refit",
                "rollouts": len(batch.scenario),
                "event_share": float(batch.event.mean()),
                "components_moved": int((ess >= float(k.refit_min_ess)).sum()),
                "component_ess": ess.reshape(self.sc.count, -1).round(2).tolist(),
            }
        )

    def _cover(self, common: dict) -> Tuned:
        """The covering searches, per scenario one per learned driver and window."""
        k, pl = self.k, self.platoon
        masks = cover_masks(pl.m, int(k.windows), common["relevant"], pl.learned)  # (K, P)
        cover = self._search(
            common,
            len(masks),
            np.tile(masks, (self.sc.count, 1)),
            (_DESIGN, 1),
            candidates=int(k.cover_candidates),
            rounds=int(k.cover_rounds),
            refine=int(k.cover_refine),
        )
        cover.cover = {"searches": [describe(row, pl.m, int(k.windows)) for row in masks]}
        return cover

    def _mean_paths(
        self, theta: np.ndarray, scenario: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Severity, event and cost ½‖μ‖² (N,) of the mean-path rollouts of the shifts
        ``theta`` (N, P) (rows of ``flatten``) in ``scenario`` (N,)."""
        proposal = unflatten(theta, self.platoon.m, int(self.k.windows))
        size, out = int(self.k.batch), []
        for start in range(0, len(scenario), size):
            rows = np.arange(start, min(start + size, len(scenario)))
            b = simulate(
                self.sc,
                self.platoon,
                proposal,
                scenario[rows],
                0,  # a mean path draws nothing
                str(self.k.event),
                self.k.threshold,
                rows=rows,
                mean_path=True,
            )
            out.append((b.severity, b.event, -b.log_w))  # log_w = -½‖μ‖² (no defensive)
        if self.bar is not None:
            self.bar.advance(len(scenario))
        return tuple(np.concatenate(x) for x in zip(*out, strict=True))

    def final(
        self, proposal: Proposal, shard: int, n: int
    ) -> tuple[pd.DataFrame, pd.DataFrame, dict]:
        """One shard's samples, its most likely failures and its failure-level counts."""
        samples, failures = [], []
        lo, hi = self.trained
        beyond = {"weighted_beyond": 0.0, "weighted_steps": 0.0, "beyond": 0, "steps": 0}
        m, f_n = self.platoon.m, int(self.k.failures)
        for b, rank, batch in self._batches(proposal, n, (_FINAL, shard)):
            samples.append(
                pd.DataFrame(
                    {
                        "shard": np.int32(shard),
                        "scenario": batch.scenario.astype(np.int32),
                        "rank": rank.astype(np.int64),
                        "log_w": batch.log_w,
                        "event": batch.event,
                        "severity": batch.severity,
                        "log_density": batch.log_density,
                    }
                )
            )
            hit = np.flatnonzero(batch.event)
            if not len(hit):
                continue
            levels = batch.levels[hit][:, self.platoon.learned]  # (F, M-1, K+1)
            asked = ~np.isnan(levels)
            out = asked & ((levels < lo) | (levels > hi))
            w = np.exp(batch.log_w[hit])
            beyond["weighted_beyond"] += float((w * out.sum(axis=(1, 2))).sum())
            beyond["weighted_steps"] += float((w * asked.sum(axis=(1, 2))).sum())
            beyond["beyond"] += int(out.sum())
            beyond["steps"] += int(asked.sum())
            best = hit[np.argsort(-batch.log_density[hit], kind="stable")[:f_n]]
            if f_n:
                frame = failure_frame(batch, best, m)
                frame["failure_key"] = f"{shard}:{b}:" + frame.pop("row").astype(str)
                failures.append(frame)
        return (
            pd.concat(samples, ignore_index=True)[list(SAMPLE_COLUMNS)],
            top_failures(failures, f_n),
            beyond,
        )

    def plain(self, n: int) -> pd.DataFrame:
        """Plain Monte Carlo: ``n`` naturalistic rollouts per scenario."""
        natural = Proposal.naturalistic(self.sc.count, self.platoon.m, int(self.k.windows))
        return pd.concat(
            [
                pd.DataFrame(
                    {
                        "shard": 0,
                        "scenario": b.scenario,
                        "rank": rank,
                        "log_w": 0.0,
                        "event": b.event,
                    }
                )
                for _, rank, b in self._batches(natural, n, (_PLAIN,))
            ],
            ignore_index=True,
        )


def check_tuned(tuned: Tuned, k: DictConfig) -> None:
    """An event never seen in tuning is an error that says what to change."""
    if tuned.events:
        return
    nearer = " or ask for a nearer event (risk.event=gap_below / ttc_below with risk.threshold)"
    if k.method == "design":
        raise TailqError(
            f"risk.event={k.event}: no mean-path rollout of the design search"
            f" ({tuned.rollouts} rollouts) had the event with"
            f" shifts up to risk.max_shift={k.max_shift:g}; the lowest severity reached was"
            f" {tuned.best:.3g}; raise risk.max_shift, risk.design_rounds or"
            " risk.design_candidates, start the search stressed (risk.start=-1: the"
            " learned drivers brake; +1: they accelerate)," + nearer
        )
    raise TailqError(
        f"risk.event={k.event}: no rollout of the {len(tuned.stages)} cross-entropy"
        f" stages ({tuned.rollouts} rollouts) had the event; the lowest severity"
        f" reached was {tuned.best:.3g} (level {tuned.stages[-1]['level_median']:.3g}"
        " at the last stage); raise risk.stages or risk.ce_rollouts, start stressed"
        " (risk.start=-1: the learned drivers brake; +1: they accelerate)," + nearer
    )
