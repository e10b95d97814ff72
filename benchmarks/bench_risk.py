"""tailq risk: the importance-sampling estimate against plain Monte Carlo, and its efficiency."""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import known_truth_dataset, train_run
from tailq.config import compose
from tailq.errors import TailqError


def _risk(run_dir: Path, tmp: Path, overrides: list[str]) -> tuple[dict, float, Path]:
    """``tailq risk`` in-process (its table not printed); its metrics.json, wall time and
    output directory."""
    from tailq.risk.task import run

    start = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        out = run(
            compose(
                "risk",
                [
                    f"run={run_dir}",
                    f"paths.root={tmp}",
                    "progress=false",
                    "risk.failures=0",
                    *overrides,
                ],
            )
        )
    return json.loads((out / "metrics.json").read_text()), time.perf_counter() - start, out


# the risk.* settings that change plain Monte Carlo's estimate (the others tune the proposal)
PLAIN_KEYS = ("risk.event=", "risk.threshold=")


def _fmt(x: float | None, f: str = "{:.3g}") -> str:
    return "-" if x is None else f.format(x)


def reference(
    run_dir: Path, tmp: Path, common: list[str], plain: int, path: Path | None
) -> tuple[dict, float, bool]:
    """The plain Monte Carlo estimate of the check's p (and its seconds): read from ``path``
    where it holds one of the same run, rollout configuration, event and size, else computed
    (beside a small IS run that ``tailq risk`` needs first) and saved there, so that later
    studies do not recompute it. The last item says whether it was read."""
    same = [o for o in common if not o.startswith("risk.") or o.startswith(PLAIN_KEYS)]
    key = {"run": str(Path(run_dir).resolve()), "overrides": same, "plain": plain}
    if path is not None and path.exists():
        saved = json.loads(path.read_text())
        if saved["key"] == key:
            return saved["plain_mc"], saved["seconds"], True
    ref, took, _ = _risk(
        run_dir, tmp, [*common, f"risk.plain={plain}", "risk.rollouts=2", "risk.cover=false"]
    )
    if path is not None:
        path.write_text(
            json.dumps({"key": key, "plain_mc": ref["plain_mc"], "seconds": took}, indent=1)
        )
    return ref["plain_mc"], took, False


def unbiased(
    run_dir: Path,
    tmp: Path,
    common: list[str],
    plain: int,
    seeds: int,
    rollouts: int,
    ref_path: Path | None = None,
    first_seed: int = 0,
) -> list[str]:
    """IS CIs over ``seeds`` seeds from ``first_seed`` on against one plain Monte Carlo
    estimate of the same p (the seeds first: the reference may still be on its way to
    ``ref_path`` from another process, e.g. the other half of the seeds)."""
    rows, wall = [], 0.0
    for seed in range(first_seed, first_seed + seeds):
        m, t, _ = _risk(run_dir, tmp, [*common, f"risk.seed={seed}", f"risk.rollouts={rollouts}"])
        wall += t
        rows.append((seed, m))
        print(  # the seeds take long: progress (and the numbers) as they come
            f"seed {seed}: {m['estimate']:.4g} [{m['ci'][0]:.4g}, {m['ci'][1]:.4g}]"
            f" ESS {m['ess']:.3g}, {m['rollouts']:.0f} rollouts, {t:.0f} s",
            file=sys.stderr,
            flush=True,
        )
    mc, took, read = reference(run_dir, tmp, common, plain, ref_path)
    lines = [
        f"Plain Monte Carlo: {mc['rollouts']:.0f} rollouts, {mc['event_rollouts']} events,"
        f" p = {_fmt(mc['estimate'])} [{_fmt(mc['ci'][0])}, {_fmt(mc['ci'][1])}]"
        f" ({took:.0f} s; {'read from ' + str(ref_path) if read else 'computed'}); per"
        " scenario "
        + ", ".join(
            f"{_fmt(r['estimate'])} ({r['event_rollouts']} events)"
            for r in mc.get("per_scenario", [])
        )
        + ".",
        "",
        "| seed | IS estimate | 95 % CI | rel. half-width | ESS | rollouts | covers plain |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    covered = 0
    for seed, m in rows:
        hit = m["ci"][0] <= mc["estimate"] <= m["ci"][1]
        covered += hit
        lines.append(
            f"| {seed} | {_fmt(m['estimate'])} | [{_fmt(m['ci'][0])},"
            f" {_fmt(m['ci'][1])}] | {_fmt(m['rel_half_width'])} | {_fmt(m['ess'])} |"
            f" {m['rollouts']:.0f} | {'yes' if hit else 'no'} |"
        )
    est = np.array([m["estimate"] for _, m in rows])
    ess = np.array([m["ess"] for _, m in rows])
    lines += [
        "",
        f"The IS 95 % CIs cover the plain estimate in {covered} of {seeds} seeds"
        f" ({wall:.0f} s for the {seeds} seeds). Mean IS estimate {_fmt(est.mean())}"
        f" ± {_fmt(est.std(ddof=1) / np.sqrt(len(est)) if len(est) > 1 else None)} (its"
        f" standard error over the seeds) against plain {_fmt(mc['estimate'])};"
        f" median ESS {_fmt(float(np.median(ess)))} (range {_fmt(ess.min())}–{_fmt(ess.max())});"
        f" median rollouts {np.median([m['rollouts'] for _, m in rows]):.0f}.",
        "",
    ]
    return lines


def efficiency(runs: dict[str, Path], tmp: Path, common: list[str], rhos: list[float]) -> list[str]:
    lines = [
        "| drivers | ρ | p̂ (log10) | 95 % CI | rel. half-width | ESS | events |"
        " design cost ½‖x*‖² per scenario | rollouts (tuning) | acceleration | wall s |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, run_dir in runs.items():
        for rho in rhos:
            try:
                m, took, _ = _risk(run_dir, tmp, [*common, f"rollout.rho={rho}"])
            except TailqError as err:  # e.g. no event in tuning: say so, go on
                lines.append(f"| {name} | {rho:g} | {err} |" + " |" * 8)
                continue
            cost = m["tuning"]["design_cost"] or []
            lines.append(
                f"| {name} | {rho:g} | {_fmt(m['estimate'])}"
                f" ({_fmt(m['log10_estimate'], '{:.2f}')}) |"
                f" [{_fmt(m['ci'][0])}, {_fmt(m['ci'][1])}] | {_fmt(m['rel_half_width'])} |"
                f" {_fmt(m['ess'])} | {m['event_rollouts']} |"
                f" {', '.join('/'.join(_fmt(x, '{:.1f}') for x in c) for c in cost) or '-'} |"
                f" {m['rollouts']:.0f} ({m['tuning']['rollouts']}) |"
                f" {_fmt(m['acceleration'])} | {took:.0f} |"
            )
    return lines


def _platoon(run_dir: Path, duration: float):
    """The check's scenarios (3 of the test split, ``duration`` s) and platoon: the ACC behind
    2 of the run's drivers at ρ = 0.9, style 0, as ``tailq risk`` builds them."""
    from tailq.api import load
    from tailq.data.dataset import load_prepared
    from tailq.risk.sampler import Platoon
    from tailq.rollout.ego import load_ego
    from tailq.rollout.scenarios import held_out_scenarios

    learned = load(run_dir)
    prepared = load_prepared(learned.summary["dataset"])
    sc = held_out_scenarios(prepared, duration, 3, 0)
    ego = load_ego("tailq.rollout.ego:ACC", {})
    return sc, Platoon(learned.model, ego, 2, 3, 0.9, 0.0, prepared.feature_set, learned.name)


def throughput(run_dir: Path, duration: float, rollouts: int, repeats: int = 3) -> list[str]:
    """Rollouts/s of the batched engine with the run's drivers (naturalistic, ρ = 0.9, behind
    the ACC in 3 scenarios), the stacked MLP's inference in blocks (the default) against one
    pass over all rows, alternated; and whether both gave the same severities and events."""
    import tailq.models.nets as nets
    from tailq.risk.proposal import Proposal
    from tailq.risk.sampler import simulate

    sc, platoon = _platoon(run_dir, duration)
    scenario = np.repeat(np.arange(sc.count), rollouts // sc.count)
    natural = Proposal.naturalistic(sc.count, 3, 5)
    blocks = nets.INFERENCE_ROWS
    rates, outs = {"blocks": [], "one pass": []}, {}
    for _ in range(repeats):
        for name, rows in (("one pass", 10**12), ("blocks", blocks)):
            nets.INFERENCE_ROWS = rows
            start = time.perf_counter()
            b = simulate(sc, platoon, natural, scenario, 7, "ttc_below", 12.0)
            rates[name].append(len(scenario) / (time.perf_counter() - start))
            outs[name] = (b.severity, b.event)
    nets.INFERENCE_ROWS = blocks
    same = all(np.array_equal(x, y) for x, y in zip(outs["blocks"], outs["one pass"], strict=True))
    lines = [
        f"Batched engine, {len(scenario)} naturalistic rollouts of {duration:g} s per call,"
        f" {repeats} calls per variant, alternated; same severities and events: {same}.",
        "",
        "| stacked MLP inference | rollouts/s (median) | calls |",
        "| --- | --- | --- |",
    ]
    for name, label in (("one pass", "one pass over all rows"), ("blocks", f"blocks of {blocks}")):
        r = rates[name]
        lines.append(f"| {label} | {np.median(r):.0f} | {', '.join(f'{x:.0f}' for x in r)} |")
    ratio = np.median(rates["blocks"]) / np.median(rates["one pass"])
    return [*lines, "", f"Blocks ÷ one pass: {ratio:.2f}×.", ""]


def variance(
    run_dir: Path,
    tmp: Path,
    common: list[str],
    rollouts: int,
    plain: int,
    duration: float,
    ttc: float,
) -> list[str]:
    """The IS estimator's *true* relative variance per rollout, E[p/q | event] / p − 1, from
    naturalistic failures: one study (seed 0), then ``plain`` naturalistic rollouts of its
    scenario with the largest estimate, their innovations' sufficient statistics and the
    study's mixture density ratio q/p at the failures among them. The weighted sample itself
    cannot see where q is small; this can."""
    from tailq.risk.proposal import Proposal, component_log_ratios
    from tailq.risk.sampler import simulate

    m, _, out = _risk(run_dir, tmp, [*common, f"risk.rollouts={rollouts}"])
    prop = Proposal.from_dict(json.loads((out / "proposal.json").read_text()))
    row = max(m["per_scenario"], key=lambda r: r["estimate"])
    sc, platoon = _platoon(run_dir, duration)
    natural = Proposal.naturalistic(sc.count, platoon.m, prop.eps.shape[2])
    stats = []
    for start in range(0, plain, 4096):
        n = min(4096, plain - start)
        b = simulate(
            sc, platoon, natural, np.full(n, row["scenario"]), 1000 + start, "ttc_below", ttc
        )
        stats.append(tuple(x[b.event] for x in (b.x_u0, b.x_eta, b.eps_sum, b.eps_count)))
    x_u0, x_eta, eps_sum, eps_count = (np.concatenate(x) for x in zip(*stats, strict=True))
    s = component_log_ratios(
        prop, np.full(len(x_u0), row["scenario"]), platoon.learned, x_u0, x_eta, eps_sum, eps_count
    )
    lam = float(m["risk"]["defensive"])
    log_q = np.logaddexp(
        np.log(lam), np.log1p(-lam) + np.logaddexp.reduce(s, axis=1) - np.log(prop.components)
    )  # log q/p at each naturalistic failure
    rel_var = float(np.mean(np.exp(-log_q)) / (len(log_q) / plain) - 1)
    return [
        f"Scenario {row['scenario']} (the largest IS estimate of seed 0): {plain} naturalistic"
        f" rollouts, {len(log_q)} failures (p = {len(log_q) / plain:.3g}); the study's"
        f" {prop.components}-component mixture at them: log q/p from {log_q.min():.2f} to"
        f" {log_q.max():.2f}, {np.mean(log_q < 0):.0%} below 0.",
        "",
        "| IS p̂ (this scenario) | its sample rel. half-width | true relative variance per"
        " rollout | true rel. half-width at its rollouts |",
        "| --- | --- | --- | --- |",
        f"| {_fmt(row['estimate'])} | {_fmt(row['rel_half_width'])} | {rel_var:.3g} |"
        f" {1.96 * np.sqrt(max(rel_var, 0.0) / row['samples']):.3g} |",
        "",
    ]


def main(a: argparse.Namespace) -> str:
    torch.set_num_threads(a.threads)
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        runs = {}
        if a.run:  # a trained run instead of training one per method
            runs["QR" if "QR" in Path(a.run).name else Path(a.run).name] = Path(a.run)
        else:
            prepared = known_truth_dataset(tmp, a.recordings, a.minutes, None)
            with contextlib.redirect_stdout(io.StringIO()):
                for method in a.methods:
                    runs[method.upper()] = train_run(
                        tmp, prepared.path, [f"method={method}"], None, None
                    )["run_dir"]
        torch.set_num_threads(a.threads)  # training pinned one thread per job
        base = [
            "rollout.ego=tailq.rollout.ego:ACC",
            "rollout.style=0",
            f"rollout.followers={a.followers}",
            f"rollout.scenarios={a.scenarios}",
            f"risk.method={a.method}",
            f"risk.ce_rollouts={a.ce_rollouts}",
            f"risk.stages={a.stages}",
            f"risk.pool={str(not a.per_scenario).lower()}",
            f"risk.windows={a.windows}",
            f"risk.design_points={a.design_points}",
            *a.set,
        ]
        check = [
            *base,
            f"rollout.duration={a.check_duration}",
            "rollout.rho=0.9",
            "risk.event=ttc_below",
            f"risk.threshold={a.ttc}",
        ]
        lines = [
            f"Data: {a.recordings} generated recordings × {a.minutes:g} min; models with"
            f" the default trainer; the ACC (tailq.rollout.ego:ACC) behind {a.followers}"
            f" learned drivers, {a.scenarios} test-split scenarios; risk.method={a.method}"
            + (
                " (design search defaults)"
                if a.method == "design"
                else f", {a.ce_rollouts} rollouts per scenario and stage, at most {a.stages}"
                f" stages ({'per scenario' if a.per_scenario else 'pooled'})"
            )
            + f"; {a.windows} windows; {a.design_points} design point(s) per scenario;"
            " defensive mixture 0.1; style 0.",
            "",
            f"**Unbiasedness**: event min TTC < {a.ttc:g} s within {a.check_duration:g} s,"
            f" QR drivers, ρ = 0.9, {a.rollouts_check} final rollouts per scenario.",
            "",
        ]
        first = next(iter(runs.values()))
        if "throughput" in a.parts:
            lines += throughput(first, a.check_duration, a.throughput_rollouts)
        if "variance" in a.parts:
            lines += variance(
                first, tmp, check, a.rollouts_check, a.variance_plain, a.check_duration, a.ttc
            )
        if "unbiased" in a.parts:
            lines += unbiased(
                first,
                tmp,
                check,
                a.plain,
                a.seeds,
                a.rollouts_check,
                a.reference,
                first_seed=a.first_seed,
            )
        if "efficiency" not in a.parts:
            return "\n".join(lines)
        lines += [
            f"**Efficiency**: collisions of the ACC within {a.duration:g} s,"
            f" {a.rollouts} final rollouts per scenario, the tuning started stressed by"
            f" risk.start={a.start:g}. Acceleration = the rollouts plain"
            " MC needs for the same relative half-width at p̂, p̂ (1 − p̂) / Var(p̂), ÷ the"
            " rollouts used, tuning included; log10 p̂ from the log weights"
            " (metrics.json's log10_estimate).",
            "",
        ]
        lines += efficiency(
            runs,
            tmp,
            [
                *base,
                f"rollout.duration={a.duration}",
                "risk.event=collision",
                f"risk.rollouts={a.rollouts}",
                f"risk.start={a.start}",
            ],
            a.rhos,
        )
    return "\n".join(lines)


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--recordings", type=int, default=3)
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--methods", nargs="+", default=["qr", "aqf-nlsq"])
    p.add_argument("--run", help="a trained run to drive instead of training --methods")
    p.add_argument("--method", choices=["design", "ce"], default="design")  # risk.method
    p.add_argument("--windows", type=int, default=5)  # risk.windows
    p.add_argument("--design-points", type=int, default=1)  # risk.design_points
    p.add_argument(
        "--parts",
        nargs="+",
        choices=["throughput", "variance", "unbiased", "efficiency"],
        default=["unbiased", "efficiency"],
    )
    p.add_argument("--scenarios", type=int, default=10)
    p.add_argument("--followers", type=int, default=2)
    p.add_argument("--ce-rollouts", type=int, default=200)
    p.add_argument("--stages", type=int, default=8)
    p.add_argument("--duration", type=float, default=10.0)  # s, the efficiency study
    p.add_argument("--rollouts", type=int, default=2000)
    p.add_argument("--rhos", type=float, nargs="+", default=[0.0, 0.9, 0.99])
    p.add_argument("--check-duration", type=float, default=4.0)  # s, the unbiasedness check
    p.add_argument("--ttc", type=float, default=12.0)  # s; p ≈ 2e-3 at ρ = 0.9 in 4 s
    p.add_argument("--plain", type=int, default=20000)  # plain MC rollouts per scenario
    p.add_argument("--rollouts-check", type=int, default=500)
    # the plain Monte Carlo reference of the check, read from here if it holds one of the
    # same run and configuration, else computed and written here
    p.add_argument("--reference", type=Path)
    # more tailq risk overrides for every study, e.g. --set risk.refit=300 risk.cover=false
    p.add_argument("--set", nargs="*", default=[])
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--first-seed", type=int, default=0)  # seeds from here (split a study)
    p.add_argument("--throughput-rollouts", type=int, default=1500)  # per call
    p.add_argument("--variance-plain", type=int, default=12000)  # naturalistic rollouts
    p.add_argument("--start", type=float, default=-1.0)  # the collisions' stressed first stage
    p.add_argument("--per-scenario", action="store_true")  # risk.pool=false
    p.add_argument("--threads", type=int, default=2)
    print(main(p.parse_args()))
