"""Prepared datasets: a fingerprinted directory of parquet splits and a manifest."""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from tailq.errors import TailqError

__all__ = ["SCHEMA_VERSION", "Prepared", "load_prepared"]

SCHEMA_VERSION = 1


@dataclass
class Prepared:
    """A prepared dataset on disk."""

    path: Path
    manifest: dict

    @property
    def fingerprint(self) -> str:
        return self.manifest["fingerprint"]

    @property
    def feature_names(self) -> list[str]:
        return [f["name"] for f in self.manifest["features"]]

    @property
    def action_names(self) -> list[str]:
        return [a["name"] for a in self.manifest["actions"]]

    @property
    def feature_set(self) -> str:
        return self.manifest["feature_set"]

    def split_path(self, split: str) -> Path:
        path = self.path / f"{split}.parquet"
        if not path.is_file():
            raise TailqError(f"{self.path}: prepared dataset has no {split} split")
        return path

    def frame(self, split: str, columns: list[str] | None = None) -> pd.DataFrame:
        """The whole split as a DataFrame."""
        return pq.read_table(self.split_path(split), columns=columns).to_pandas()

    def arrays(self, split: str) -> tuple[np.ndarray, np.ndarray]:
        """``(states (N, F), actions (N, D))`` as float64 in physical units."""
        df = self.frame(split, self.feature_names + self.action_names)
        return df[self.feature_names].to_numpy(np.float64), df[self.action_names].to_numpy(
            np.float64)

    def batches(self, split: str, batch_rows: int = 65_536,
                columns: list[str] | None = None) -> Iterator[pd.DataFrame]:
        """Stream a split in row batches so memory stays bounded for any size."""
        for batch in pq.ParquetFile(self.split_path(split)).iter_batches(
                batch_size=batch_rows, columns=columns):
            yield batch.to_pandas()


def load_prepared(path: str | Path) -> Prepared:
    """Open a prepared dataset directory, checking its manifest."""
    path = Path(path)
    manifest_path = path / "manifest.json"
    if not manifest_path.is_file():
        raise TailqError(f"{path}: not a prepared dataset (no manifest.json); run `tailq prepare`")
    try:
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise TailqError(f"{manifest_path}: unreadable manifest ({err})") from None
    if manifest.get("schema_version") != SCHEMA_VERSION:
        raise TailqError(f"{manifest_path}: schema_version {manifest.get('schema_version')} is not"
                         f" {SCHEMA_VERSION}; prepare the data again")
    return Prepared(path=path, manifest=manifest)
