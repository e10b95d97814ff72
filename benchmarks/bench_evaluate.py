"""Benchmark of ``tailq evaluate``: 1 M test rows x 9 levels x 6 models on the CPU."""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from tailq.data.dataset import SCHEMA_VERSION, file_digest
from tailq.data.features import ACTION_SETS, FEATURE_SETS
from tailq.evaluation.evaluate import evaluate_methods
from tailq.evaluation.options import BootstrapConfig
from tailq.evaluation.plan import Method, Settings
from tailq.models import MODELS, Normalizer, build_model

__all__ = ["make_dataset", "make_methods", "main"]

# The paper's six methods; kinds not (yet) registered are replaced by the first registered ones.
PAPER = [
    ("QR", "qr", {}),
    ("DGP", "dgp", {}),
    ("ANF-affine", "anf", {"transformer": "affine"}),
    ("ANF-nlsq", "anf", {"transformer": "nlsq"}),
    ("AQF-affine", "aqf", {"transformer": "affine"}),
    ("AQF-nlsq", "aqf", {"transformer": "nlsq"}),
]


class Closed(torch.nn.Module):
    """A closed-form Gaussian stand-in: its forward pass costs nothing next to the metrics."""

    kind = "closed"
    fixed_levels = None  # any level

    def __init__(self, n_actions: int, scale: float) -> None:
        super().__init__()
        self.n_actions, self.scale = n_actions, scale

    def quantiles(self, s, alphas, a_cond=None):
        z = torch.special.ndtri(torch.as_tensor(alphas, dtype=s.dtype))  # (L,)
        mu = 0.01 * (s[:, :1] - 15.0)  # (N, 1) m/s²
        return (mu + self.scale * z)[..., None].expand(-1, -1, self.n_actions)


def make_dataset(root: Path, rows: int, feature_set: str = "1d", vehicles: int = 20_000) -> Path:
    """A prepared dataset of ``rows`` random test rows (the metric pipeline does not care)."""
    rng = np.random.default_rng(0)
    feats, acts = list(FEATURE_SETS[feature_set]), list(ACTION_SETS[feature_set])
    frame = pd.DataFrame(rng.uniform(0.5, 30.0, (rows, len(feats))), columns=feats)
    for a in acts:
        frame[a] = rng.normal(0.0, 0.5, rows)
    vid = np.sort(rng.integers(0, vehicles, rows))  # rows of a vehicle are contiguous
    frame.insert(0, "recording_id", (vid % 60 + 1).astype("int32"))
    frame.insert(1, "vehicle_id", vid.astype("int32"))
    frame["override"] = False
    path = root / "prepared"
    path.mkdir()
    # load_prepared wants every split; the metric pipeline reads only the test split
    splits = {"train": frame.head(100), "val": frame.head(100), "test": frame}
    for split, rows_of in splits.items():
        pq.write_table(
            pa.Table.from_pandas(rows_of, preserve_index=False), path / f"{split}.parquet"
        )
    norm = {
        "features": {f: {"mean": 15.0, "std": 8.0} for f in feats},
        "actions": {a: {"mean": 0.0, "std": 0.5} for a in acts},
    }
    (path / "manifest.json").write_text(
        json.dumps(
            {
                "schema_version": SCHEMA_VERSION,
                "fingerprint": "bench",
                "feature_set": feature_set,
                "features": [{"name": f, "unit": ""} for f in feats],
                "actions": [{"name": a, "unit": "m/s^2"} for a in acts],
                "norm": norm,
                "rows": {split: len(rows_of) for split, rows_of in splits.items()},
                "oracle": None,
                "outputs": {f"{s}.parquet": file_digest(path / f"{s}.parquet") for s in splits},
            }
        )
    )
    return path


def make_methods(n_features: int, n_actions: int, real: bool = True) -> list[Method]:
    """Six untrained tailq models with default sizes, one per paper method (a registered kind
    stands in for a missing one), or six closed-form stand-ins (``real=False``)."""
    if not real:
        return [Method(f"closed#{k}", Closed(n_actions, 0.3 + 0.05 * k)) for k in range(6)]
    norm = Normalizer([15.0] * n_features, [8.0] * n_features, [0.0] * n_actions, [0.5] * n_actions)
    available = [p for p in PAPER if p[1] in MODELS]
    methods = []
    for k, (name, kind, hp) in enumerate(PAPER):
        if kind not in MODELS:
            name, kind, hp = available[k % len(available)]
            name = f"{name}#{k}"
        torch.manual_seed(k)
        methods.append(Method(name, build_model(kind, n_features, n_actions, norm, **hp).eval()))
    return methods


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--rows", type=int, default=1_000_000, help="rows, closed-form models")
    parser.add_argument("--real-rows", type=int, default=100_000, help="rows, tailq models")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--features", default="1d")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    f, d = len(FEATURE_SETS[args.features]), len(ACTION_SETS[args.features])
    print(
        f"| evaluate {args.features}, 9 levels + 3 intervals, bootstrap 200, {args.device} |"
        " rows | models (kinds) | CRPS grid | median s | runs s |"
    )
    print("| --- | --- | --- | --- | --- | --- |")
    for label, rows, real in (
        ("metric pipeline", args.rows, False),
        ("tailq models", args.real_rows, True),
    ):
        if rows <= 0:
            continue
        with tempfile.TemporaryDirectory() as tmp:
            data = make_dataset(Path(tmp), rows, args.features)
            methods = make_methods(f, d, real)
            for m in methods:
                m.model.to(args.device)
            kinds = ",".join(sorted({m.model.kind for m in methods}))
            for grid in (0, 99):
                settings = Settings(
                    crps_grid=grid,
                    bootstrap=BootstrapConfig(n=200),
                    device=args.device,
                    progress=False,
                )
                times = []
                for _ in range(args.repeats):
                    start = time.perf_counter()
                    evaluate_methods(methods, settings, dataset=data)
                    times.append(time.perf_counter() - start)
                print(
                    f"| {label} | {rows:,} | {len(methods)} ({kinds}) | {grid} |"
                    f" {statistics.median(times):.1f} | {', '.join(f'{t:.1f}' for t in times)} |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
