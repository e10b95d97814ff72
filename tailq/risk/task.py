"""``tailq risk``: P(event per encounter) of a vehicle under test among naturalistic drivers."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
from omegaconf import DictConfig, OmegaConf
from rich.console import Console
from rich.table import Table

from tailq.api import load
from tailq.data.dataset import load_prepared
from tailq.device import resolve_device
from tailq.errors import TailqError
from tailq.progress import progress
from tailq.risk.design import (
    cover_masks,
    describe,
    design_point,
    flatten,
    prune,
    scaled,
    unflatten,
)
from tailq.risk.estimate import estimate
from tailq.risk.figures import convergence, plot_convergence
from tailq.risk.proposal import Proposal
from tailq.risk.sampler import Batch, Platoon, failure_frame, seed_of, simulate
from tailq.risk.shards import SAMPLE_COLUMNS, read_shards, shard_sizes, top_failures
from tailq.risk.tuning import Tuned, cross_entropy, mixture_update
from tailq.rollout.ego import load_ego
from tailq.rollout.platoon import Event, script_leader
from tailq.rollout.plots import plot_spacetime
from tailq.rollout.scenarios import Scenarios, held_out_scenarios
from tailq.rollout.task import check_features, ego_params, write_parquet
from tailq.runs import (
    atomic_write_json,
    atomic_write_text,
    discard_on_failure,
    json_safe,
    new_run_dir,
    provenance,
)

__all__ = ["run", "persistence"]

# stream keys of seed_of: the CE stages, the final stage's shards, plain Monte Carlo, the
# design search's directions, the refit stages
_CE, _FINAL, _PLAIN, _DESIGN, _REFIT = 0, 1, 2, 3, 4


def persistence(r: DictConfig, run_dir: Path) -> dict:
    """ρ and style of the naturalistic level process: ``rollout.rho`` / ``rollout.style`` where
    set, else estimated from the run's training split (``tailq.rollout.persistence``)."""
    out = {"rho": r.rho, "style": r.style, "source": "config"}
    if r.rho is not None and r.style is not None:
        return out
    try:
        from tailq.rollout.persistence import estimate_persistence
    except ImportError:
        raise TailqError(
            "rollout.rho / rollout.style: null asks for the persistence estimated"
            " from the run's data, which this tailq cannot do yet; set both, e.g."
            " rollout.rho=0.9 rollout.style=0"
        ) from None
    est = estimate_persistence(run_dir)
    out = {
        "rho": est.rho if r.rho is None else r.rho,
        "rho_ci": list(est.rho_ci),
        "style": est.style if r.style is None else r.style,
        "style_ci": list(est.style_ci),
        "n_vehicles": est.n_vehicles,
        "frame_rate": est.frame_rate,
        "source": "estimated from the training split"
        if r.rho is None and r.style is None
        else "estimated where null, else config",
    }
    return out


def _relevant(rho: float, style: float) -> dict[str, bool]:
    """Which innovations move the levels: η only with a style share, u_0 and ε_t only with
    an AR part, ε_t only if ρ < 1."""
    return {"eta": style > 0, "u0": style < 1, "eps": style < 1 and rho < 1}


def _concat(batches: list[Batch]) -> Batch:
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


class _Study:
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
            "relevant": _relevant(pl.rho, pl.style),
            "learned": pl.learned,
            "start": start,
        }
        if k.method == "design":
            return self._design(common)

        def stage(proposal: Proposal, i: int) -> Batch:
            return _concat([b for _, _, b in self._batches(proposal, int(k.ce_rollouts), (_CE, i))])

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
        batch = _concat([b for _, _, b in self._batches(mix, int(k.refit), (_REFIT, stage))])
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


def _check_tuned(tuned: Tuned, k: DictConfig) -> None:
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


def _plain_keys(results: dict) -> dict:
    """Plain Monte Carlo's pooled keys, with each scenario's estimate, CI and events."""
    per = [
        {key: r[key] for key in ("scenario", "estimate", "ci", "event_rollouts", "samples")}
        for r in results["per_scenario"]
    ]
    return {**results["pooled"], "per_scenario": per}


def _costs(tuning: dict) -> list[list[float]] | None:
    """Per scenario the costs of every mixture component's search (design and cover)."""
    cover = tuning.get("cover")
    if cover is None or tuning["design_cost"] is None:
        return tuning["design_cost"]
    return [a + b for a, b in zip(tuning["design_cost"], cover["cost"], strict=True)]


def _trained_range(learned) -> tuple[float, float]:
    """The outer levels the run was trained at (a QR without a tail is flat beyond them)."""
    levels = learned.model.fixed_levels
    levels = list(levels) if levels is not None else learned.summary["levels"]
    return float(min(levels)), float(max(levels))


def _check_model(learned, variant) -> None:
    if not callable(getattr(learned.model, "quantiles_at", None)) or not callable(
        getattr(learned.model, "sample", None)
    ):
        raise TailqError(
            f"rollout.variant={variant}: {learned.name} predicts only the levels"
            f" {learned.model.fixed_levels}, and tailq risk needs every level;"
            " use the run's model or its gpd variant"
        )


def _report(
    results: dict,
    beyond: dict,
    trained: tuple[float, float],
    k: DictConfig,
    cost: list[float] | None = None,
) -> dict:
    """The pooled keys at the top of metrics.json, the failure-level shares and warnings
    (``cost``: per scenario its design points' ½‖x*‖², inf or null where none was found)."""
    pooled = results["pooled"]
    warn = []
    missing = [
        s for s, c in enumerate(cost or []) if not any(x is not None and np.isfinite(x) for x in c)
    ]
    if missing:
        warn.append(
            f"the design search found no event point for scenarios {missing} (up to"
            f" risk.max_shift={k.max_shift:g}): they were sampled naturalistically, so their"
            " estimates are plain Monte Carlo"
        )
    if pooled["ess"] < float(k.ess_warning):
        warn.append(
            f"the weighted sample's effective size is {pooled['ess']:.3g}, below"
            f" risk.ess_warning={k.ess_warning:g}: the CI may be too narrow (a few"
            " weights dominate); raise risk.rollouts"
            + (" or risk.ce_rollouts" if k.get("method") == "ce" else "")
            + ", or risk.defensive"
        )
    for w in warn:
        print(f"warning: {w}", file=sys.stderr, flush=True)
    share = {
        "trained_range": list(trained),
        "weighted_share": beyond["weighted_beyond"] / beyond["weighted_steps"]
        if beyond["weighted_steps"]
        else None,
        "share": beyond["beyond"] / beyond["steps"] if beyond["steps"] else None,
        **beyond,
    }
    return {
        **pooled,
        "per_scenario": results["per_scenario"],
        "warnings": warn,
        "failure_levels_beyond_trained": share,
    }


def _print(metrics: dict) -> None:
    table = Table(title=f"P({metrics['risk']['event']}) per {metrics['duration_s']:g} s encounter")
    for col in (
        "scenario",
        "estimate",
        "95 % CI",
        "rel. half-width",
        "ESS",
        "rollouts",
        "acceleration",
    ):
        table.add_column(col, justify="right")

    def fmt(v) -> str:
        return "-" if v is None else f"{v:.3g}"

    for r in [*metrics["per_scenario"], {**metrics, "scenario": "pooled"}]:
        table.add_row(
            str(r["scenario"]),
            fmt(r["estimate"]),
            f"[{fmt(r['ci'][0])}, {fmt(r['ci'][1])}]",
            fmt(r["rel_half_width"]),
            fmt(r["ess"]),
            fmt(r["rollouts"]),
            fmt(r["acceleration"]),
        )
    Console().print(table)


def _write(
    out: Path,
    metrics: dict,
    samples: pd.DataFrame,
    failures: pd.DataFrame,
    proposal: dict,
    curve: pd.DataFrame,
    plain_curve: pd.DataFrame | None,
    title: str,
) -> None:
    atomic_write_json(out / "proposal.json", proposal)
    write_parquet(samples, out / "samples.parquet")
    empty = pd.DataFrame({"failure": pd.Series([], dtype="int32")})
    write_parquet(failures if len(failures) else empty, out / "failures.parquet")
    write_parquet(curve, out / "convergence.parquet")
    atomic_write_json(out / "metrics.json", json_safe(metrics))
    plot_convergence(
        curve,
        int(metrics["tuning"]["rollouts"]),
        plain_curve,
        title,
        out / "figures" / "convergence.png",
    )


def _merge(cfg: DictConfig) -> Path:
    """Combine shard runs' weighted samples into one estimate, exactly as one run would."""
    shards = read_shards([str(p) for p in cfg.merge])
    first = shards[0].metrics
    samples = (
        pd.concat([s.samples for s in shards], ignore_index=True)
        .sort_values(["shard", "scenario", "rank"], kind="stable")
        .reset_index(drop=True)
    )
    k = OmegaConf.create(first["risk"])
    ce = np.asarray(first["tuning"]["per_scenario_rollouts"], np.float64)
    results = estimate(samples, ce, float(k.defensive), int(k.bootstrap), int(k.seed))
    beyond = {
        key: sum(s.metrics["failure_levels_beyond_trained"][key] for s in shards)
        for key in ("weighted_beyond", "weighted_steps", "beyond", "steps")
    }
    failures = top_failures([s.failures for s in shards if len(s.failures)], int(k.failures))
    trained = tuple(first["failure_levels_beyond_trained"]["trained_range"])
    metrics = {
        **first,
        **provenance(),
        "merged": [str(s.path) for s in shards],
        "shards_run": sorted(int(x) for x in samples["shard"].unique()),
        **_report(results, beyond, trained, k, _costs(first["tuning"])),
    }
    metrics["failures"] = _failure_rows(failures)
    out = new_run_dir(cfg.paths.root, "risk", "merge")
    with discard_on_failure(out):
        atomic_write_text(out / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
        _write(
            out,
            metrics,
            samples,
            failures,
            shards[0].proposal,
            convergence(samples, weighted=True),
            None,
            f"{first['model']}: merged shards",
        )
    _print(metrics)
    return out


def _failure_rows(failures: pd.DataFrame) -> list[dict]:
    if not len(failures):
        return []
    g = failures.groupby("failure", sort=True).first()
    return [
        {
            "failure": int(i),
            "scenario": int(r["scenario"]),
            "log_density": float(r["log_density"]),
            "log_weight": float(r["log_weight"]),
            "severity": float(r["severity"]),
            "key": r["failure_key"],
        }
        for i, r in g.iterrows()
    ]


def run(cfg: DictConfig) -> Path:
    """Estimate the event's probability per encounter; returns the new output directory."""
    if cfg.merge:
        return _merge(cfg)
    if cfg.run is None:
        raise TailqError(
            "run: tailq risk needs the training run whose drivers it samples;"
            " add run=<run dir> (or merge=[<risk dirs>] to merge shards)"
        )
    r, k = cfg.rollout, cfg.risk
    if not r.ego:
        raise TailqError(
            "rollout.ego: tailq risk estimates how often a vehicle under test"
            " crashes and none is set; add rollout.ego=<module:Class>, e.g."
            " rollout.ego=tailq.rollout.ego:ACC"
        )
    if r.engine != "batched":
        raise TailqError(
            f"rollout.engine={r.engine}: tailq risk estimates in the batched"
            " engine; use rollout.engine=batched"
        )
    if r.policy != "model":
        raise TailqError(
            f"rollout.policy={r.policy}: tailq risk drives the run's learned"
            " model; use rollout.policy=model"
        )
    device = resolve_device(cfg.device)
    run_dir = Path(str(cfg.run))
    learned = load(run_dir, variant=r.variant, device=device)
    _check_model(learned, r.variant)
    level = persistence(r, run_dir)
    prepared = load_prepared(learned.summary["dataset"])
    check_features(learned, prepared)
    sc = held_out_scenarios(prepared, float(r.duration), int(r.scenarios), int(r.seed))
    events = [Event(float(e.start), float(e.duration), float(e.accel)) for e in r.events]
    sc = script_leader(sc, str(r.leader), events)
    ego_policy = load_ego(str(r.ego), ego_params(r.ego_params))
    followers = int(r.followers)
    ego = 0 if r.ego_position == "leader" else followers
    platoon = Platoon(
        learned.model,
        ego_policy,
        ego,
        followers + 1,
        float(level["rho"]),
        float(level["style"]),
        prepared.feature_set,
        learned.name,
    )
    trained = _trained_range(learned)
    study = _Study(cfg, sc, platoon, trained)
    sizes = shard_sizes(int(k.rollouts), int(k.shards))
    shards = list(range(int(k.shards))) if k.shard is None else [int(k.shard)]
    tuning = (
        (
            (int(k.design_candidates) * int(k.design_rounds) + 4 * int(k.design_refine))
            * int(k.design_points)
            + (int(k.cover_candidates) * int(k.cover_rounds) + 4 * int(k.cover_refine))
            * 2
            * int(r.followers)
            * int(k.windows)
            * bool(k.cover)
        )
        * (1 + int(k.design_bisections))
        + int(k.refit) * int(k.refit_stages)
        if k.method == "design"
        else int(k.ce_rollouts) * int(k.stages)
    )  # at most, per scenario
    total = sc.count * (tuning + sum(sizes[i] for i in shards) + int(k.plain))
    with progress("risk", total=total, unit="rollouts", enabled=bool(cfg.progress)) as bar:
        study.bar = bar
        tuned = study.tune()
        _check_tuned(tuned, k)
        proposal = Proposal(
            tuned.proposal.u0,
            tuned.proposal.eta,
            tuned.proposal.eps,
            float(k.defensive),
            tuned.proposal.components,
        )
        parts = [study.final(proposal, i, sizes[i]) for i in shards]
        plain = study.plain(int(k.plain)) if int(k.plain) else None
    samples = pd.concat([p[0] for p in parts], ignore_index=True)
    failures = top_failures([p[1] for p in parts], int(k.failures))
    beyond = {key: sum(p[2][key] for p in parts) for key in parts[0][2]}
    ce = np.full(sc.count, tuned.rollouts / sc.count)
    results = estimate(samples, ce, float(k.defensive), int(k.bootstrap), int(k.seed))
    proposal_dict = proposal.to_dict()
    metrics = {
        **provenance(),
        "run": str(run_dir.resolve()),
        "model": learned.name,
        "variant": r.variant,
        "dataset": str(prepared.path),
        "engine": "batched",
        "scenarios": sc.count,
        "duration_s": sc.steps * sc.dt,
        "steps": sc.steps,
        "frame_rate": sc.frame_rate,
        "risk": OmegaConf.to_container(k) | {"shard": None},
        "vehicle_under_test": {
            "class": str(r.ego),
            "params": ego_params(r.ego_params),
            "position": str(r.ego_position),
            "vehicle": ego + 1,
        },
        "platoon": ["ego" if j == ego else learned.name for j in range(platoon.m)],
        "leader": str(r.leader),
        "events": [vars(e) for e in events],
        "level_process": {**level, "centre": 0.5},
        "proposal": {
            "family": "mean shifts of u_0, eta and eps_t (piecewise constant over"
            " risk.windows windows) per position, "
            + (
                f"a mixture of {k.design_points} design points"
                + (" and the covering searches' points " if k.cover else " ")
                if k.method == "design"
                else ""
            )
            + ("shared by all scenarios" if k.pool and k.method == "ce" else "per scenario"),
            "sha256": hashlib.sha256(json.dumps(proposal_dict).encode()).hexdigest(),
        },
        "tuning": {
            "method": str(k.method),
            "rollouts": tuned.rollouts,
            "stages": tuned.stages,
            "events": tuned.events,
            "per_scenario_rollouts": ce.tolist(),
            "design_cost": tuned.cost,
            "cover": tuned.cover,
        },
        "shards_run": shards,
        **_report(
            results, beyond, trained, k, _costs({"design_cost": tuned.cost, "cover": tuned.cover})
        ),
        "plain_mc": _plain_keys(estimate(plain, np.zeros(sc.count), 1.0, 0, 0))
        if plain is not None
        else None,
    }
    metrics["failures"] = _failure_rows(failures)
    name = learned.name or "model"
    tag = (
        str(r.tag)
        if r.get("tag")
        else "-".join(
            [name, str(k.event), f"rho{platoon.rho:g}", str(r.ego).rpartition(":")[2]]
            + ([f"shard{k.shard}"] if k.shard is not None else [])
        )
    )
    out = new_run_dir(cfg.paths.root, "risk", tag)
    title = f"{name}: {str(r.ego).rpartition(':')[2]}, {k.event}, ρ = {platoon.rho:g}"
    with discard_on_failure(out):  # a full disk or Ctrl-C leaves no half-written study
        atomic_write_text(out / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
        write_parquet(sc.table, out / "scenarios.parquet")
        _write(
            out,
            metrics,
            samples,
            failures,
            proposal_dict,
            convergence(samples, weighted=True),
            convergence(plain, weighted=False) if plain is not None else None,
            title,
        )
        for i in failures["failure"].unique() if len(failures) else []:
            g = failures[failures["failure"] == i]
            s = int(g["scenario"].iloc[0])
            plot_spacetime(
                g,
                sc,
                s,
                f"{title}: failure {i} (scenario {s})",
                out / "figures" / f"failure_{i:03d}.png",
            )
    _print(metrics)
    return out
