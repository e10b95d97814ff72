"""ACC under test among learned tail drivers: collision rate and min TTC per level and ρ."""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from benchmarks.bench_models import _train
from benchmarks.bench_training import _prepared
from tailq.config import compose

ALPHAS = (0.5, 0.95, 0.99)
RHOS = (0.0, 0.9, 1.0)
# the repeatable safety test: the head brakes hard at t = 3 s while the platoon follows
BRAKE = "rollout.events=[{start: 3, duration: 2, accel: -6}]"


def _rollout(run_dir: Path, tmp: Path, overrides: list[str]) -> tuple[dict, float]:
    from tailq.rollout.task import run

    start = time.perf_counter()
    out = run(compose("rollout", [f"run={run_dir}", f"paths.root={tmp}", "progress=false",
                                  "rollout.plot_scenarios=0", *overrides]))
    return json.loads((out / "metrics.json").read_text()), time.perf_counter() - start


def _cell(stat: dict, fmt: str) -> str:
    value, (lo, hi) = stat.get("value", stat.get("rate")), stat["ci"]
    return "–" if value is None else f"{fmt.format(value)} [{fmt.format(lo)}, {fmt.format(hi)}]"


def main(recordings: int, minutes: float, dataset: str | None, scenarios: int, samples: int,
         followers: int) -> str:
    alphas = f"rollout.alphas=[{','.join(map(str, ALPHAS))}]"
    lines = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        prepared = _prepared(tmp, recordings, minutes, dataset)
        qr = _train(tmp, prepared.path, ["method=qr"], None, None)["run_dir"]
        for position in ("leader", "follower"):
            common = [f"rollout.scenarios={scenarios}", f"rollout.followers={followers}",
                      "rollout.ego=tailq.rollout.ego:ACC", f"rollout.ego_position={position}",
                      BRAKE, alphas, f"rollout.samples={samples}"]
            arms = {"constant α": ["rollout.mode=fixed"]} | {
                f"process ρ = {rho:g}": ["rollout.mode=process", f"rollout.rho={rho}",
                                         "rollout.baseline_idm=false"] for rho in RHOS}
            rows, idm, seconds = {}, None, 0.0
            for label, extra in arms.items():
                metrics, took = _rollout(qr, tmp, [*common, *extra])
                seconds += took
                safety = metrics["vehicle_under_test"]["safety"]
                rows[label] = {r["alpha"]: r for r in safety
                               if r["policy"] in ("QR", "QR-process")}
                idm = next((r for r in safety if r["policy"] == "IDM"), idm)
                n = metrics["scenarios"]
            where = ("ahead of" if position == "leader" else "behind")
            lines += [f"**ACC {where} {followers} QR drivers**, the head braking at −6 m/s² for"
                      f" 2 s from t = 3 s; {n} test-split scenarios × 10 s; process arms"
                      f" {samples} drivers per scenario and level. Collision = the ACC hit or"
                      " was hit; cut short = its episode ended with a crash ahead of it; min TTC"
                      " of the pairs it belongs to; 95 % CIs resampling scenarios"
                      f" ({seconds:.0f} s of rollouts).", ""]
            for key, title, fmt in (("collision", "collision rate", "{:.3f}"),
                                    ("cut_short", "cut short by a crash ahead", "{:.3f}"),
                                    ("min_ttc_median", "median min TTC (s)", "{:.2f}"),
                                    ("min_ttc_p05", "5 % min TTC (s)", "{:.2f}")):
                lines += [f"| {title} | " + " | ".join(f"α = {a:g}" for a in ALPHAS) + " |",
                          "| --- |" + " --- |" * len(ALPHAS)]
                lines += [f"| {label} | " + " | ".join(_cell(rows[label][a][key], fmt)
                                                       for a in ALPHAS) + " |" for label in rows]
                if idm is not None:
                    lines.append(f"| IDM drivers | {_cell(idm[key], fmt)} |" + " |" * (
                        len(ALPHAS) - 1))
                lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--recordings", type=int, default=3)
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--dataset", help="a prepared dataset directory instead of generated data")
    p.add_argument("--scenarios", type=int, default=400)
    p.add_argument("--samples", type=int, default=8)
    p.add_argument("--followers", type=int, default=5)
    a = p.parse_args()
    print(main(a.recordings, a.minutes, a.dataset, a.scenarios, a.samples, a.followers))
