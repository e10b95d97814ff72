"""``tailq risk``: P(event per encounter) of a vehicle under test among naturalistic drivers."""

from __future__ import annotations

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
from tailq.risk.estimate import estimate
from tailq.risk.figures import convergence, plot_convergence
from tailq.risk.proposal import Proposal
from tailq.risk.sampler import Platoon
from tailq.risk.shards import read_shards, shard_sizes, top_failures
from tailq.risk.study import Study, check_tuned
from tailq.rollout.ego import load_ego
from tailq.rollout.platoon import Event, script_leader
from tailq.rollout.plots import plot_spacetime
from tailq.rollout.scenarios import held_out_scenarios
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
    study = Study(cfg, sc, platoon, trained)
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
        check_tuned(tuned, k)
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
