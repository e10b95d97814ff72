"""``tailq rollout``: closed-loop follower rollouts of a trained run, metrics and figures."""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from omegaconf import DictConfig, OmegaConf
from rich.table import Table

from tailq.api import Run, load, predicts
from tailq.console import console
from tailq.data.dataset import Prepared, load_prepared
from tailq.data.features import FEATURE_SETS
from tailq.device import resolve_device
from tailq.errors import TailqError
from tailq.evaluation.figure_formats import figure_formats
from tailq.progress import progress
from tailq.rollout.batched import simulate_batched
from tailq.rollout.ego import load_ego
from tailq.rollout.highway import simulate_highway
from tailq.rollout.metrics import final_quantile_metrics, rollout_metrics, summarise
from tailq.rollout.platoon import Event, platoon_drivers, script_leader
from tailq.rollout.plots import plot_platoon, plot_risk, plot_scenario, plot_spacetime, plot_summary
from tailq.rollout.policies import IDMPolicy, QuantilePolicy, SampledPolicy
from tailq.rollout.processes import LevelProcess, ProcessPolicy
from tailq.rollout.safety import ego_safety
from tailq.rollout.scenarios import held_out_scenarios
from tailq.rollout.trajectories import concat_rollouts, log_rollouts
from tailq.runs import (
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    discard_on_failure,
    json_safe,
    new_run_dir,
    provenance,
)

__all__ = ["ENGINES", "run", "ego_params", "check_features", "write_parquet"]

ENGINES = {"batched": simulate_batched, "highway_env": simulate_highway}


def _check_levels(model, alphas: list[float]) -> None:
    """The fixed levels must be among the trained ones of a model that predicts only those
    (a GPD variant: or beyond its tail thresholds)."""
    trained = model.fixed_levels
    missing = [a for a in alphas if not predicts(model, a)]
    if missing:
        raise TailqError(
            f"rollout.alphas {missing} are not among the levels the"
            f" {model.kind.upper()} run was trained for, {trained}"
        )


@dataclass
class Arm:
    """One batch of rollouts: the platoon's drivers (front to back) and, per rollout, its
    scenario, level and sample number."""

    name: str
    drivers: list
    scenario: np.ndarray  # (R,)
    alpha: np.ndarray | None = None  # (R,)
    sample: np.ndarray | None = None  # (R,)


def ego_params(node) -> dict:
    """``rollout.ego_params`` as the keyword arguments of the vehicle under test."""
    return {} if node is None else OmegaConf.to_container(node)


def check_features(run: Run, prepared: Prepared) -> None:
    """The model must take the states the rollout builds: those of the dataset's feature set."""
    names = FEATURE_SETS[prepared.feature_set]
    n_features = run.base.n_features
    if n_features != len(names):
        raise TailqError(
            f"{run.path / 'model.pt'}: a model of {n_features} features"
            f" cannot drive the {prepared.feature_set} rollout of {prepared.path},"
            f" whose states have {len(names)} ({', '.join(names)})"
        )


def _arms(cfg: DictConfig, run: Run, n: int) -> list[Arm]:
    """Every batch of rollouts to simulate."""
    r = cfg.rollout
    ego = load_ego(str(r.ego), ego_params(r.ego_params)) if r.ego else None
    m = int(r.followers) + (ego is not None)

    def platoon(policy) -> list:
        return platoon_drivers(policy, ego, int(r.followers), str(r.ego_position))

    arms, scenarios = [], np.arange(n)
    if r.policy == "model":
        model, name = run.model, run.name
        if r.mode != "fixed" and not callable(getattr(model, "sample", None)):
            raise TailqError(
                f"rollout.variant={r.variant}: {name} predicts only the levels"
                f" {model.fixed_levels}; use rollout.mode=fixed"
            )
        alphas = [float(a) for a in r.alphas]
        k = int(r.samples)
        if r.mode in ("fixed", "both"):
            _check_levels(model, alphas)
            alpha = np.tile(alphas, n)
            arms.append(
                Arm(
                    name,
                    platoon(QuantilePolicy(model, np.repeat(alpha, m), name)),
                    np.repeat(scenarios, len(alphas)),
                    alpha,
                )
            )
        if r.mode == "process":
            alpha = np.tile(np.repeat(alphas, k), n)  # (R,) each level's k drivers per scenario
            process = LevelProcess(np.repeat(alpha, m), float(r.rho), float(r.style), int(r.seed))
            arms.append(
                Arm(
                    f"{name}-process",
                    platoon(ProcessPolicy(model, process, f"{name}-process")),
                    np.repeat(scenarios, len(alphas) * k),
                    alpha,
                    np.tile(np.arange(k), n * len(alphas)),
                )
            )
        if r.mode in ("sample", "both", "process"):
            arms.append(
                Arm(
                    f"{name}-sampled",
                    platoon(SampledPolicy(model, int(r.seed), f"{name}-sampled")),
                    np.repeat(scenarios, k),
                    None,
                    np.tile(np.arange(k), n),
                )
            )
    if r.policy == "idm" or r.baseline_idm:
        idm = IDMPolicy(**OmegaConf.to_container(r.idm), name="IDM")
        arms.append(Arm("IDM", platoon(idm), scenarios))
    return arms


def write_parquet(frame: pd.DataFrame, path: Path) -> None:
    """``frame`` as a zstd parquet file, written atomically."""
    buffer = io.BytesIO()
    pq.write_table(pa.Table.from_pandas(frame, preserve_index=False), buffer, compression="zstd")
    atomic_write_bytes(path, buffer.getvalue())


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.3g}"


def _print(summary: list[dict], safety: list[dict] | None) -> None:
    table = Table(title="rollout summary")
    for col in (
        "policy",
        "alpha",
        "vehicle",
        "rollouts",
        "collision",
        "min DHW",
        "THW<0.5",
        "ADE",
        "FDE",
        "speed dev ratio",
    ):
        table.add_column(col, justify="right")
    for r in summary:
        table.add_row(
            r["policy"],
            _fmt(r["alpha"]),
            f"{r['vehicle']} {r['driver']}",
            str(r["rollouts"]),
            _fmt(r["collision_rate"]),
            _fmt(r["min_dhw_mean"]),
            _fmt(r["thw_low_share_mean"]),
            _fmt(r["ade_mean"]),
            _fmt(r["fde_mean"]),
            _fmt(r["speed_dev_ratio_median"]),
        )
    console().print(table)
    if not safety:
        return
    table = Table(title="vehicle under test (95 % CIs over scenarios)")
    for col in (
        "policy",
        "alpha",
        "rollouts",
        "collision",
        "rear-ended",
        "cut short",
        "closing in",
        "median min TTC s",
    ):
        table.add_column(col, justify="right")
    for r in safety:
        table.add_row(
            r["policy"],
            _fmt(r["alpha"]),
            str(r["rollouts"]),
            *(
                _interval(r[k]["rate"], r[k]["ci"])
                for k in ("collision", "rear_ended", "cut_short", "closing")
            ),
            _interval(r["min_ttc_median"]["value"], r["min_ttc_median"]["ci"]),
        )
    console().print(table)


def _interval(value: float | None, ci: list) -> str:
    return "-" if value is None else f"{value:.3g} [{_fmt(ci[0])}, {_fmt(ci[1])}]"


def run(cfg: DictConfig) -> Path:
    """Roll out the run ``cfg.run`` on test-split scenarios; returns the new output directory."""
    r = cfg.rollout
    device = resolve_device(cfg.device)
    run_dir = Path(str(cfg.run))
    learned = load(run_dir, variant=r.variant, device=device)
    summary = learned.summary
    prepared = load_prepared(summary["dataset"])
    sc = held_out_scenarios(prepared, float(r.duration), int(r.scenarios), int(r.seed))

    events = [Event(float(e.start), float(e.duration), float(e.accel)) for e in r.events]
    sc = script_leader(sc, str(r.leader), events)
    if r.policy == "model":
        check_features(learned, prepared)
    arms = _arms(cfg, learned, sc.count)

    simulate, results = ENGINES[str(r.engine)], []
    for arm in arms:
        with progress(
            f"rollout {arm.name}",
            total=len(arm.scenario) * len(arm.drivers) * sc.steps,
            unit="vehicle-steps",
            enabled=bool(cfg.progress),
        ) as bar:
            results.append(
                simulate(
                    sc,
                    arm.drivers,
                    arm.scenario,
                    feature_set=prepared.feature_set,
                    alpha=arm.alpha,
                    sample=arm.sample,
                    name=arm.name,
                    on_step=bar.advance,
                )
            )
    logged = not events and r.leader == "log"  # a scripted head has no logged ground truth
    if logged:
        results.append(log_rollouts(sc))

    per_rollout = pd.concat(
        [rollout_metrics(ro, sc, logged, float(r.settle_s)) for ro in results], ignore_index=True
    )
    table = summarise(per_rollout)
    policy = per_rollout["policy"]
    sampled = per_rollout[policy.str.endswith("-sampled")]
    compared = {
        "fixed": per_rollout[per_rollout["alpha"].notna() & ~policy.str.endswith("-process")],
        "process": per_rollout[policy.str.endswith("-process")],
    }
    compared = {k: v for k, v in compared.items() if len(v)}
    drivers = arms[0].drivers if arms else []
    ego_position = (1 if r.ego_position == "leader" else int(r.followers) + 1) if r.ego else None
    metrics = {
        **provenance(),
        "run": str(run_dir.resolve()),
        "model": summary.get("name"),
        "variant": r.variant,
        "dataset": str(prepared.path),
        "engine": str(r.engine),
        "scenarios": sc.count,
        "duration_s": sc.steps * sc.dt,
        "steps": sc.steps,
        "frame_rate": sc.frame_rate,
        "dhw_definition": sc.dhw_definition,
        "collision_rule": "net gap <= 0 ends the episode of the vehicle and of every vehicle"
        " behind it at that step",
        "platoon": [d.name for d in drivers],
        "leader": str(r.leader),
        "events": [vars(e) for e in events],
        "mode": str(r.mode),
        "level_process": {
            "rho": float(r.rho),
            "style": float(r.style),
            "levels": "QR: linear in alpha between the sorted trained levels,"
            " flat beyond the outer ones; other models: exact",
        }
        if r.mode == "process"
        else None,
        "summary": table,
        "final_position_quantiles": final_quantile_metrics(
            sampled, compared, sc, [float(a) for a in r.alphas], logged
        )
        if len(sampled)
        else None,
        "vehicle_under_test": {
            "class": str(r.ego),
            "params": ego_params(r.ego_params),
            "position": str(r.ego_position),
            "vehicle": ego_position,
            "safety": ego_safety(
                per_rollout[policy != "log"], ego_position, int(r.bootstrap), int(r.seed)
            ),
        }
        if ego_position
        else None,
        "per_scenario": per_rollout[
            ~policy.str.endswith("-sampled") & ~policy.str.endswith("-process")
        ]
        .drop(columns=["sample"])
        .to_dict(orient="records"),
    }

    name = summary.get("name") or "model"
    tag = (
        str(r.tag)
        if r.get("tag")
        else "-".join(
            [name, str(r.policy), str(r.mode)]
            + ([f"rho{r.rho:g}"] if r.mode == "process" else [])
            + ([f"x{r.followers}"] if r.followers != 1 else [])
            + ([str(r.ego).rpartition(":")[2]] if r.ego else [])
        )
    )
    out = new_run_dir(cfg.paths.root, "rollout", tag)
    with discard_on_failure(out):  # a full disk or Ctrl-C leaves no half-written rollout
        atomic_write_text(out / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
        write_parquet(sc.table, out / "scenarios.parquet")
        trajectories = concat_rollouts(results)
        write_parquet(trajectories, out / "trajectories.parquet")
        write_parquet(per_rollout, out / "rollout_metrics.parquet")
        atomic_write_json(out / "metrics.json", json_safe(metrics))
        figures, formats = out / "figures", figure_formats(cfg.figures)
        for i in range(min(int(r.plot_scenarios), sc.count) if formats else 0):
            rec, fol, lead = (
                int(sc.table[c].iloc[i]) for c in ("recording_id", "follower_id", "leader_id")
            )
            title = f"{name}: recording {rec}, follower {fol} behind {lead}"
            plot_scenario(
                trajectories,
                i,
                arms[0].name if arms else name,
                title,
                figures / f"scenario_{i:03d}.png",
                formats,
            )
            if len(drivers) > 1:
                g = trajectories[trajectories["policy"] == arms[0].name]
                plot_spacetime(g, sc, i, title, figures / f"spacetime_{i:03d}.png", formats)
                plot_platoon(g, i, title, figures / f"platoon_{i:03d}.png", formats)
        if formats:
            plot_summary(
                table,
                f"{name}: {sc.count} scenarios, {sc.steps * sc.dt:g} s",
                figures / "summary.png",
                formats,
            )
        if formats and metrics["vehicle_under_test"]:
            plot_risk(
                metrics["vehicle_under_test"]["safety"],
                f"{metrics['vehicle_under_test']['class']} as {r.ego_position}",
                figures / "risk.png",
                formats,
            )
    _print(
        table, metrics["vehicle_under_test"]["safety"] if metrics["vehicle_under_test"] else None
    )
    return out
