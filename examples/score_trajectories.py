"""Score your own trajectories with a trained run: quantiles, PIT levels and draws (tailq.load)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import tailq
from tailq.data.formats import get_format


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("run", type=Path, help="a training run directory (tailq train's output)")
    run = tailq.load(parser.parse_args().run)
    print(f"{run.name}: features {', '.join(run.feature_names)}; variants {run.variants or '-'}")

    # Trajectories in any registered format, as the normalised track table: here the
    # recordings the run's own dataset was prepared from.
    manifest = json.loads((Path(run.summary["dataset"]) / "manifest.json").read_text())
    source = manifest["source"]
    tracks = get_format(source["format"]).read(Path(source["root"]), source["recordings"][0],
                                               manifest["filters"])
    samples = run.features(tracks)  # keys, the model's inputs and the observed actions
    print(f"{len(samples)} following states from recording {tracks.recording_id}")

    q = run.quantiles(samples, [0.01, 0.5, 0.99])  # a DataFrame: a_lon@0.01, a_lon@0.5, ...
    print(q.head(3).round(3).to_string())
    inside = ((samples["a_lon"] >= q["a_lon@0.01"]) & (samples["a_lon"] <= q["a_lon@0.99"]))
    print(f"share of actions inside the 98% interval: {inside.mean():.3f}")

    pit = run.cdf(samples, samples)["a_lon"]  # the model's level of each observed action
    counts, _ = np.histogram(pit, bins=10, range=(0, 1))
    print("PIT histogram (flat when calibrated):", " ".join(map(str, counts)))

    draws = run.sample(samples.head(2), n=5, seed=0)  # 5 draws for each of two states
    print(draws.round(3).to_string())


if __name__ == "__main__":
    main()
