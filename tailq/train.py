"""``tailq train``: fit a quantile model on a prepared dataset, in a new run directory."""

from __future__ import annotations

import copy
import io
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from tailq import logs
from tailq.console import console
from tailq.data.dataset import Prepared, load_prepared
from tailq.device import fits_on, resolve_device
from tailq.errors import Interrupted, TailqError
from tailq.models import (
    Normalizer,
    QuantileModel,
    build_model,
    load_model,
    read_checkpoint,
    save_model,
)
from tailq.models.base import pinball_loss
from tailq.models.bounds import resolve_bounds
from tailq.models.conditional_tail import check_levels, fit_configured
from tailq.models.conformal import check_bins, check_calibration, fit_calibration
from tailq.models.registry import model_class
from tailq.models.tails import tail_levels
from tailq.optim import LevelAdam, make_schedule
from tailq.progress import progress
from tailq.runs import (
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    discard_on_failure,
    new_run_dir,
    provenance,
    read_yaml,
)

__all__ = ["batch_rows", "validation_scores", "validation_pinball", "EarlyStopping", "fit", "run"]

VAL_SEED = 12345  # fixed RNG for stochastic validation losses (AQF's Monte Carlo alphas)
# keys or prefixes a resumed run takes; paths.* only say where new outputs would go; tail and
# calibrate.bins/by are fitted after training, onto a copy of the run (docs/models.md)
RESUME_OVERRIDABLE = ("trainer.", "resume", "device", "progress", "paths.", "hydra.")
REFIT_KEYS = ("tail", "calibrate.bins", "calibrate.by")
RESUME_KEYS = (
    "epoch",
    "history",
    "best_val",
    "bad_epochs",
    "best_epoch",
    "best",
    "model",
    "optim",
    "scheduler",
    "order_rng",
    "torch_rng",
)  # of last.pt


def batch_rows(batch_size: int | None, n_train: int) -> int:
    """Rows per training batch: ``batch_size``, or for None about 128 batches an epoch, within
    [256, 4096] rows.

    A one-cycle run needs enough steps to settle the tail levels (1.5 k over 12 epochs held
    the test pinball of the plateau schedule at 148 k and 508 k rows), while larger batches run
    faster per row: so the batch grows with the data, up to where it stops paying.

    Example:
        >>> batch_rows(None, 150_000), batch_rows(None, 10_000_000), batch_rows(1024, 10)
        (1172, 4096, 1024)
    """
    if batch_size is not None:
        return int(batch_size)
    return min(4096, max(256, math.ceil(n_train / 128)))


def _tensors(prepared: Prepared, split: str) -> tuple[torch.Tensor, torch.Tensor]:
    s, a = prepared.arrays(split)
    return torch.tensor(s, dtype=torch.float32), torch.tensor(a, dtype=torch.float32)


def calibration_rows(prepared: Prepared, fraction: float, seed: int) -> np.ndarray:
    """The train split's rows set aside for calibration (N,) bool: ``fraction`` of its
    vehicles, drawn with ``seed`` from their sorted keys, so never one vehicle on both sides."""
    keys = prepared.frame("train", ["recording_id", "vehicle_id"])
    vehicles = keys.drop_duplicates().sort_values(["recording_id", "vehicle_id"])
    n_cal = max(1, round(fraction * len(vehicles)))
    if n_cal >= len(vehicles):
        raise TailqError(
            f"calibrate.fraction={fraction:g} leaves no training vehicle out of {len(vehicles)}"
        )
    pick = np.random.default_rng(seed).permutation(len(vehicles))[:n_cal]
    chosen = vehicles.iloc[pick].assign(_cal=True)
    return (
        keys.merge(chosen, how="left", on=["recording_id", "vehicle_id"])["_cal"]
        .eq(True)
        .to_numpy()
    )


def _vehicles(prepared: Prepared, split: str, rows: np.ndarray | None = None) -> np.ndarray:
    """A vehicle index (n,) of each row of ``split`` (of its ``rows``, a mask, if given):
    rows of one vehicle share it, numbered from 0 in the order of their keys."""
    keys = prepared.frame(split, ["recording_id", "vehicle_id"])
    keys = (keys if rows is None else keys[rows]).to_numpy(np.int64)
    return np.unique(keys, axis=0, return_inverse=True)[1].ravel()


def _place(splits: list[tuple[torch.Tensor, ...]], device: torch.device) -> list[tuple]:
    """The splits on ``device`` when they fit there, so batches need no host copies; else in
    pinned host memory, copied a batch at a time."""
    n_bytes = sum(t.numel() * t.element_size() for split in splits for t in split)
    if fits_on(device, n_bytes):
        return [tuple(t.to(device) for t in split) for split in splits]
    print(
        f"note: the splits ({n_bytes / 2**30:.1f} GiB) exceed half the free memory of"
        f" {device}; batches are copied from host memory",
        flush=True,
    )
    return [tuple(t.pin_memory() for t in split) for split in splits]


@torch.no_grad()
def _val_loss(model: QuantileModel, s: torch.Tensor, a: torch.Tensor, batch: int) -> torch.Tensor:
    """Validation loss, per level (L,) for a model with independent levels, else a scalar (1,)."""
    device = next(model.parameters()).device
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(VAL_SEED)
        total = None
        for i in range(0, len(s), batch):
            s_b, a_b = s[i : i + batch].to(device), a[i : i + batch].to(device)
            part = (
                model.per_level_loss(s_b, a_b)
                if model.independent_levels
                else model.loss(s_b, a_b).reshape(1)
            )
            total = part * len(s_b) + (0 if total is None else total)
    return total / len(s)


@torch.no_grad()
def validation_scores(
    model: QuantileModel, s: torch.Tensor, a: torch.Tensor, levels: list[float], batch: int = 65_536
) -> tuple[torch.Tensor, float]:
    """The mean pinball loss (m/s^2) per level and action dim, shape (L, D), and the fraction of
    rows whose quantiles decrease somewhere across the sorted levels (in any dim).

    Dimension j > 0 is scored conditionally on the true actions before it, as in the paper.
    """
    device = next(model.parameters()).device
    alphas = torch.tensor(levels, dtype=s.dtype, device=device)
    ascending = alphas.argsort()
    total = torch.zeros(len(levels), a.shape[1], dtype=torch.float64, device=device)
    crossed = 0
    for i in range(0, len(s), batch):
        s_b, a_b = s[i : i + batch].to(device), a[i : i + batch].to(device)
        q = model.quantiles(s_b, alphas, a_cond=a_b)  # (N, L, D)
        loss = pinball_loss(a_b[:, None, :], q, alphas[None, :, None])
        total += loss.double().sum(0)
        crossed += int((q[:, ascending].diff(dim=1) < 0).any(-1).any(-1).sum())
    return (total / len(s)).cpu(), crossed / len(s)


def validation_pinball(
    model: QuantileModel, s: torch.Tensor, a: torch.Tensor, levels: list[float], batch: int = 65_536
) -> torch.Tensor:
    """The mean pinball loss (m/s^2) per level and action dim, shape (L, D), as
    :func:`validation_scores` gives it."""
    return validation_scores(model, s, a, levels, batch)[0]


def _checkpoint(path: Path, state: dict) -> None:
    buffer = io.BytesIO()
    torch.save(state, buffer)
    atomic_write_bytes(path, buffer.getvalue())


def _best_model(model: QuantileModel, best: dict) -> QuantileModel:
    """The model assembled from the best validation state (per level for independent levels)."""
    out = copy.deepcopy(model)
    if model.independent_levels:
        out.set_trainable_levels(None)
        for level, state in enumerate(best["level_states"]):
            out.load_level_state(level, state)
    else:
        out.load_state_dict(best["state"])
    return out.eval()


class EarlyStopping:
    """Early stopping on the validation loss of each slot: every level of a model with
    independent levels (:attr:`QuantileModel.independent_levels`, QR), which keeps the best
    state of each level separately, else the one loss of the whole model.

    A slot stops after ``patience`` epochs without a lower loss; training ends when every slot
    has. Its state is ``last.pt``'s ``best_val``, ``bad_epochs``, ``best_epoch`` and ``best``.

    Example:
        >>> norm = Normalizer([0.0] * 5, [1.0] * 5, [0.0], [1.0])
        >>> qr = build_model("qr", 5, 1, norm, levels=[0.1, 0.9], hidden=4, depth=1)
        >>> stopping = EarlyStopping(qr, patience=1)
        >>> stopping.update(1, torch.tensor([1.0, 1.0])), stopping.update(2, [0.5, 2.0])
        (True, True)
        >>> stopping.best_epoch, stopping.going, stopping.stopped
        ([2, 1], [True, False], False)
    """

    def __init__(self, model: QuantileModel, patience: int, state: dict | None = None) -> None:
        self.model, self.patience = model, patience
        n_slots = len(model.fixed_levels) if model.independent_levels else 1
        state = state or {}
        self.best_val: list[float] = state.get("best_val", [math.inf] * n_slots)
        self.bad_epochs: list[int] = state.get("bad_epochs", [0] * n_slots)
        self.best_epoch: list[int] = state.get("best_epoch", [0] * n_slots)
        self.best: dict = state.get("best", {})  # "level_states" (per level) or "state"

    @property
    def going(self) -> list[bool]:
        """Whether each slot still trains."""
        return [bad < self.patience for bad in self.bad_epochs]

    @property
    def stopped(self) -> bool:
        """Every slot has stopped."""
        return not any(self.going)

    def update(self, epoch: int, val: Any) -> bool:
        """Take ``epoch``'s validation loss per slot (L,) or (1,); True if any slot improved
        (its state is then kept as its best)."""
        improved = False
        for k, going in enumerate(self.going):
            if not going:
                continue  # this level has stopped: its best state is frozen
            if float(val[k]) < self.best_val[k]:
                self.best_val[k], self.bad_epochs[k] = float(val[k]), 0
                self.best_epoch[k] = epoch
                improved = True
                self._keep(k)
            else:
                self.bad_epochs[k] += 1
        return improved

    def _keep(self, k: int) -> None:
        if self.model.independent_levels:
            self.best.setdefault("level_states", [None] * len(self.bad_epochs))[k] = {
                n: v.clone() for n, v in self.model.level_state(k).items()
            }
        else:
            self.best["state"] = copy.deepcopy(self.model.state_dict())

    def freeze_stopped(self, optimizer: torch.optim.Optimizer) -> None:
        """Stop the compute and the updates of the levels that have stopped (independent
        levels: a stopped level needs no more compute, and must not drift)."""
        if self.model.independent_levels:
            going = self.going
            self.model.set_trainable_levels([k for k, g in enumerate(going) if g])
            optimizer.set_active(going)

    def best_model(self) -> QuantileModel:
        """The model of the best validation states."""
        return _best_model(self.model, self.best)

    def state_dict(self) -> dict[str, Any]:
        return {
            "best_val": self.best_val,
            "bad_epochs": self.bad_epochs,
            "best_epoch": self.best_epoch,
            "best": self.best,
        }


def _optimizer(model: QuantileModel, tcfg: DictConfig) -> torch.optim.Optimizer:
    """Adam; independent levels each get their own Adam state (and plateau schedule, on their
    own loss), so that a level trains as it would alone."""
    lr, decay = float(tcfg.lr), float(tcfg.weight_decay)
    if model.independent_levels:
        return LevelAdam(model.parameters(), len(model.fixed_levels), lr=lr, weight_decay=decay)
    return torch.optim.Adam(model.parameters(), lr=lr, weight_decay=decay)


def _restore(
    state: dict,
    model: QuantileModel,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    order: torch.Generator,
    lr: float,
    run_dir: Path,
) -> None:
    """Load a resumed run's ``last.pt`` ``state`` into the model, the optimiser, the schedule
    and the data-order and torch RNGs; a new ``lr`` scales the rates it ran with."""
    try:
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optim"])
        scheduler.load_state_dict(state["scheduler"])
    except (KeyError, ValueError, RuntimeError) as err:
        raise TailqError(
            f"{run_dir / 'last.pt'}: cannot be resumed by this tailq version"
            f" ({str(err).splitlines()[0]}); start a new run"
        ) from None
    order.set_state(state["order_rng"])
    torch.set_rng_state(state["torch_rng"])
    # the optimiser's state holds the rates it ran with; a new trainer.lr scales them
    scheduler.rescale(lr / state.get("lr", lr))


def _train_epoch(
    model: QuantileModel,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    train: tuple,
    batch: int,
    order: torch.Generator,
    clip: float,
    epoch: int,
    run_dir: Path,
) -> float:
    """One pass over the training split in ``order``'s permutation; the mean training loss."""
    s_train, a_train = train
    device = next(model.parameters()).device
    model.train()
    # drawn on the host, so the order is the same on every device
    perm = torch.randperm(len(s_train), generator=order).to(s_train.device)
    total, seen = 0.0, 0
    for b, i in enumerate(range(0, len(perm), batch)):
        idx = perm[i : i + batch]
        loss = model.loss(
            s_train[idx].to(device, non_blocking=True), a_train[idx].to(device, non_blocking=True)
        )
        if not torch.isfinite(loss):
            raise TailqError(
                f"non-finite training loss at epoch {epoch}, batch {b};"
                f" {_after_divergence(run_dir, epoch - 1)}"
            )
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if not model.independent_levels:  # a global norm would couple independent levels
            torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
        optimizer.step()
        scheduler.step()
        total += float(loss.detach()) * len(idx)
        seen += len(idx)
    return total / seen


def fit(
    model: QuantileModel,
    train: tuple,
    val: tuple,
    tcfg: DictConfig,
    run_dir: Path,
    resume_state: dict | None = None,
    show_progress: bool = True,
) -> dict:
    """Train with early stopping on validation (:class:`EarlyStopping`), checkpointing every
    epoch; returns the state (``last.pt``'s keys but the model, optimiser, schedule and RNGs).

    The best model is ``run_dir / "model.pt"``, written whenever validation improves.
    """
    s_val, a_val = val
    optimizer = _optimizer(model, tcfg)
    batch = batch_rows(tcfg.batch_size, len(train[0]))
    epochs = int(tcfg.epochs)
    scheduler = make_schedule(optimizer, tcfg, math.ceil(len(train[0]) / batch))
    order = torch.Generator().manual_seed(int(tcfg.seed) + 1)
    state: dict[str, Any] = {"epoch": 0, "history": []}
    if resume_state is not None:
        _restore(resume_state, model, optimizer, scheduler, order, float(tcfg.lr), run_dir)
        state = {"epoch": resume_state["epoch"], "history": resume_state["history"]}
    state["lr"] = float(tcfg.lr)
    stopping = EarlyStopping(model, int(tcfg.patience), resume_state)
    stopping.freeze_stopped(optimizer)

    with progress(
        "train epoch",
        total=epochs,
        enabled=show_progress,
        completed=state["epoch"],
        unit="epochs",
        every_s=0,
    ) as bar:
        while state["epoch"] < epochs and not stopping.stopped:
            epoch = state["epoch"] + 1
            start = time.perf_counter()
            loss = _train_epoch(
                model,
                optimizer,
                scheduler,
                train,
                batch,
                order,
                float(tcfg.grad_clip),
                epoch,
                run_dir,
            )
            model.eval()
            val_loss = _val_loss(model, s_val, a_val, int(tcfg.eval_batch))
            if not torch.isfinite(val_loss).all():
                raise TailqError(
                    f"non-finite validation loss at epoch {epoch};"
                    f" {_after_divergence(run_dir, state['epoch'])}"
                )
            scheduler.epoch_end(val_loss.tolist())
            improved = stopping.update(epoch, val_loss)
            stopping.freeze_stopped(optimizer)
            state["history"].append(
                {
                    "epoch": epoch,
                    "train_loss": loss,
                    "val_loss": float(val_loss.sum()),
                    "seconds": time.perf_counter() - start,
                }
            )
            state["epoch"] = epoch
            if improved:
                save_model(stopping.best_model(), run_dir / "model.pt")
            _checkpoint(
                run_dir / "last.pt",
                {
                    **state,
                    **stopping.state_dict(),
                    "model": model.state_dict(),
                    "optim": optimizer.state_dict(),
                    "scheduler": scheduler.state_dict(),
                    "order_rng": order.get_state(),
                    "torch_rng": torch.get_rng_state(),
                },
            )
            _write_history(run_dir, state["history"])
            bar.set(epoch, info=f"loss {loss:.4f}  val {float(val_loss.sum()):.4f}")
    return {**state, **stopping.state_dict()}


def _after_divergence(run_dir: Path, epochs_done: int) -> str:
    if epochs_done == 0:
        return "training stopped before its first epoch completed; try a lower trainer.lr"
    return (
        f"training stopped. {run_dir / 'last.pt'} keeps epoch {epochs_done}:"
        f" `tailq train resume={run_dir} trainer.lr=<lower>` continues from there"
    )


def _write_history(run_dir: Path, history: list[dict]) -> None:
    lines = ["epoch,train_loss,val_loss,seconds"] + [
        f"{h['epoch']},{h['train_loss']:.8g},{h['val_loss']:.8g},{h['seconds']:.4f}"
        for h in history
    ]
    atomic_write_text(run_dir / "metrics.csv", "\n".join(lines) + "\n")


def _run_root(cfg: DictConfig) -> tuple[Path, str]:
    """Sweeps keep all their runs in the sweep directory; single runs go to paths.root/train."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    if HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN:
        return Path(HydraConfig.get().sweep.dir), ""
    return Path(cfg.paths.root), "train"


def _resume_config(cfg: DictConfig) -> tuple[DictConfig, DictConfig, Path]:
    """The resumed run's saved config, with this command's ``trainer.*``, ``tail.*`` and
    ``calibrate.bins``/``by`` overrides on top; and the saved config as it was."""
    run_dir = Path(str(cfg.resume))
    if not (run_dir / "last.pt").is_file() or not (run_dir / "config.yaml").is_file():
        raise TailqError(f"{run_dir}: not a resumable training run (no last.pt/config.yaml)")
    saved = read_yaml(
        run_dir / "config.yaml",
        "training run config",
        ("model.kind", "quantiles.levels", "trainer", "dataset"),
    )
    # runs saved before these keys existed: trained with the plateau schedule, no tail, no
    # calibration
    for key, value in (
        ("trainer.schedule", "plateau"),
        ("trainer.warmup", 0.05),
        ("tail", {"name": "none"}),
        ("calibrate", {"name": "none"}),
        ("tail.shape", "constant"),
        ("tail.scale", "spread"),
        ("tail.prior", "none"),
        ("tail.own", "never"),
    ):
        if OmegaConf.select(saved, key) is None:
            OmegaConf.update(saved, key, value, force_add=True)
    before = copy.deepcopy(saved)
    from hydra.core.hydra_config import HydraConfig

    if HydraConfig.initialized():
        changes = [o.lstrip("+~").partition("=")[0] for o in HydraConfig.get().overrides.task]
        refused = [
            k
            for k in changes
            if not k.startswith(RESUME_OVERRIDABLE)
            and k not in RESUME_OVERRIDABLE
            and k.partition(".")[0] != "tail"
            and k not in REFIT_KEYS
        ]
        if refused:
            raise TailqError(
                f"resume={run_dir} continues that run as it was configured; {', '.join(refused)}"
                " would change its model or data. Start a new run for that; a resumed run"
                " takes only trainer.*, tail.*, calibrate.bins/by, device, progress and paths.*"
                " overrides"
            )
        # a group choice (tail=gpd) first, then single keys; values as this command composed them
        for key in sorted(changes, key=lambda k: "." in k):
            if key.startswith(("trainer.", "tail")) or key in REFIT_KEYS:
                OmegaConf.update(
                    saved, key, copy.deepcopy(OmegaConf.select(cfg, key)), force_add=True
                )
    return saved, before, run_dir


def _check_resume(saved: DictConfig, cfg: DictConfig, n_train: int, run_dir: Path) -> None:
    """Refuse trainer changes a resumed run cannot follow: another seed (it drew the calibration
    vehicles and the data order) or schedule, or a one-cycle schedule of other steps."""

    def refuse(key: str, why: str) -> None:
        value = OmegaConf.select(cfg, key)
        raise TailqError(
            f"{key}={'null' if value is None else value}: resume={run_dir} was"
            f" trained with {key}={OmegaConf.select(saved, key)}; {why}. Start a"
            " new run for that"
        )

    if int(cfg.trainer.seed) != int(saved.trainer.seed):
        refuse(
            "trainer.seed",
            "the seed drew its calibration vehicles and data order, and a resumed run keeps them",
        )
    if cfg.trainer.schedule != saved.trainer.schedule:
        refuse("trainer.schedule", "a resumed run continues its learning-rate schedule")
    if cfg.trainer.schedule == "onecycle":
        for key in ("trainer.epochs", "trainer.warmup"):
            if float(OmegaConf.select(cfg, key)) != float(OmegaConf.select(saved, key)):
                refuse(
                    key,
                    "the one-cycle schedule spans the epochs it was set up for, and"
                    " would be re-stretched (trainer.schedule=plateau runs can be extended)",
                )
        if batch_rows(cfg.trainer.batch_size, n_train) != batch_rows(
            saved.trainer.batch_size, n_train
        ):
            refuse(
                "trainer.batch_size",
                "the one-cycle schedule's steps follow its batch, and would be re-stretched",
            )


def _refit_dir(source: Path, cfg: DictConfig, tag: str) -> Path:
    """A new run directory for ``source`` with other tail or calibration settings: its
    checkpoints and history copied, this config; the source run is left as it is."""
    root, sub = _run_root(cfg)
    run_dir = new_run_dir(root, sub, tag)
    for name in ("model.pt", "last.pt", "metrics.csv"):
        if (source / name).is_file():
            atomic_write_bytes(run_dir / name, (source / name).read_bytes())
    atomic_write_text(run_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    return run_dir


def _resolve_fits(
    cfg: DictConfig, model: QuantileModel, prepared: Prepared, n_val: int, calibration: tuple | None
) -> None:
    """Check, before training, what the tail and calibration fits need of the data, and set
    tail.lower/inner/upper where they are chosen from it."""
    if cfg.tail.name == "gpd" and (cfg.tail.shape, cfg.tail.scale) != ("constant", "spread"):
        # a conditional tail chooses its thresholds after training (summary.json's tail.choice)
        check_levels(
            cfg.tail.lower,
            cfg.tail.inner,
            cfg.tail.upper,
            int(cfg.tail.min_exceedances),
            n_val,
            model.fixed_levels,
        )
    elif cfg.tail.name == "gpd":
        chosen = tail_levels(
            cfg.tail.lower,
            cfg.tail.inner,
            cfg.tail.upper,
            int(cfg.tail.min_exceedances),
            n_val,
            model.fixed_levels,
        )
        if cfg.tail.lower is None:
            print(
                f"note: tail=gpd beyond the {chosen[0]:g} / {chosen[2]:g} quantiles (inner"
                f" {chosen[1]:g}): the thresholds that leave the validation split's {n_val:,}"
                f" rows at least {2 * int(cfg.tail.min_exceedances)} beyond each",
                flush=True,
            )
        for key, value in zip(("lower", "inner", "upper"), chosen, strict=True):
            OmegaConf.update(cfg, f"tail.{key}", value)
    bounds = cfg.tail.get("bounds")
    if bounds is not None and len(bounds) not in (0, len(prepared.action_names)):
        raise TailqError(
            f"tail.bounds={OmegaConf.to_container(bounds)}: one [lo, hi] per"
            f" action dim ({', '.join(prepared.action_names)}), or [] for none"
        )
    if cfg.calibrate.name == "conformal":
        units = calibration[2]  # scores: one a vehicle, or every row
        n, unit = (
            (len(calibration[0]), "row") if units is None else (len(np.unique(units)), "vehicle")
        )
        check_calibration(n, cfg.quantiles.levels, unit)
        # equal-count bins can still come out uneven on ties: fit_calibration checks each
        check_bins(
            n,
            cfg.quantiles.levels,
            int(cfg.calibrate.bins),
            str(cfg.calibrate.by),
            prepared.feature_names,
            unit,
        )


def run(cfg: DictConfig) -> Path:
    device = resolve_device(cfg.device)  # a resumed run may continue on another device
    cfg = copy.deepcopy(cfg)  # the tail's thresholds are filled in below
    resume_state = None
    if cfg.resume:
        cfg, saved, run_dir = _resume_config(cfg)
        resume_state = read_checkpoint(run_dir / "last.pt", RESUME_KEYS)
    torch.set_num_threads(int(cfg.trainer.threads))
    if cfg.dataset:
        prepared = load_prepared(cfg.dataset)
    else:
        from tailq.prepare import prepare_dataset

        prepared = prepare_dataset(cfg, progress=bool(cfg.progress))
    kind = str(cfg.model.kind)
    cls = model_class(kind)
    hparams = OmegaConf.to_container(cfg.model.get("hparams") or {}, resolve=True)
    if cls.takes_levels:
        hparams["levels"] = [float(x) for x in cfg.quantiles.levels]
    if cls.takes_transformer:
        hparams["transformer"] = OmegaConf.to_container(cfg.coupling, resolve=True)
    norm = Normalizer.from_manifest(
        prepared.manifest["norm"], prepared.feature_names, prepared.action_names
    )
    torch.manual_seed(int(cfg.trainer.seed))
    model = build_model(
        kind, len(prepared.feature_names), len(prepared.action_names), norm, **hparams
    ).to(device)
    name = model.display_name
    train = _tensors(prepared, "train")
    calibration = None
    if cfg.calibrate.name == "conformal":  # set aside before training, never trained on
        held = torch.tensor(
            calibration_rows(prepared, float(cfg.calibrate.fraction), int(cfg.trainer.seed))
        )
        # balance=oversample appends its repeats after the original rows: they are fitted
        # (if not held), never calibrated on, so each calibration row counts once
        once = held & (torch.arange(len(held)) < int(prepared.manifest["rows"]["train"]))
        calibration = tuple(t[once] for t in train)
        units = None
        if cfg.calibrate.get("unit", "row") == "vehicle":  # runs saved before it: rows
            units = _vehicles(prepared, "train", once.numpy())
        calibration = (*calibration, units)
        train = tuple(t[~held] for t in train)
    val = _tensors(prepared, "val")
    if resume_state is not None:
        _check_resume(saved, cfg, len(train[0]), run_dir)
    _resolve_fits(cfg, model, prepared, len(val[0]), calibration)
    train, val = _place([train, val], device)
    if resume_state is not None and all(
        OmegaConf.select(cfg, k) == OmegaConf.select(saved, k) for k in REFIT_KEYS
    ):
        logs.attach(run_dir)  # the resumed epochs are appended to the run's log.txt
        atomic_write_text(run_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
        return _train_into(run_dir, cfg, model, prepared, train, val, calibration, resume_state)
    if resume_state is not None:  # other fits: onto a copy, so the run is never overwritten
        source = run_dir
        finished = resume_state["epoch"] >= int(cfg.trainer.epochs) or min(
            resume_state["bad_epochs"]
        ) >= int(cfg.trainer.patience)
        run_dir = _refit_dir(source, cfg, f"{name}-{prepared.feature_set}")
        with discard_on_failure(run_dir, keep=lambda: not finished):
            logs.attach(run_dir)
            print(
                f"note: {run_dir} is {source} with the tail and calibration of this command;"
                f" {source} is left as it was",
                flush=True,
            )
            return _train_into(
                run_dir,
                cfg,
                model,
                prepared,
                train,
                val,
                calibration,
                resume_state,
                refit_of=source,
            )
    root, sub = _run_root(cfg)
    run_dir = new_run_dir(root, sub, f"{name}-{prepared.feature_set}")
    # A run that fails before its first checkpoint leaves nothing; after it, the run is
    # resumable and kept.
    with discard_on_failure(run_dir, keep=lambda: (run_dir / "last.pt").is_file()):
        logs.attach(run_dir)  # epochs stream into log.txt as they end
        OmegaConf.update(cfg, "dataset", str(prepared.path.resolve()))
        atomic_write_text(run_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
        return _train_into(run_dir, cfg, model, prepared, train, val, calibration, None)


def _train_into(
    run_dir: Path,
    cfg: DictConfig,
    model: QuantileModel,
    prepared: Prepared,
    train: tuple,
    val: tuple,
    calibration: tuple | None,
    resume_state: dict | None,
    refit_of: Path | None = None,
) -> Path:
    """Fit ``model`` in ``run_dir``, then its tails and calibration if configured, and write
    its summary (``refit_of``: the run it copies); Ctrl-C leaves it resumable."""
    levels = [float(x) for x in cfg.quantiles.levels]
    try:
        state = fit(
            model, train, val, cfg.trainer, run_dir, resume_state, show_progress=bool(cfg.progress)
        )
    except KeyboardInterrupt:
        if not (run_dir / "last.pt").is_file():
            raise
        raise Interrupted(
            f"interrupted; {run_dir} keeps its last completed epoch:"
            f" `tailq train resume={run_dir}` continues it"
        ) from None
    device = next(model.parameters()).device
    seconds = sum(h["seconds"] for h in state["history"])  # resumed runs include earlier epochs
    if not state["best"]:
        raise TailqError(f"{run_dir}: no epoch was trained (trainer.epochs={cfg.trainer.epochs})")
    best = load_model(run_dir / "model.pt", map_location=device)
    pinball, crossing = validation_scores(best, *val, levels)  # (L, D), rate
    summary = {
        "name": model.display_name,
        "table_rank": model.table_rank,
        "model": model.kind,
        "coupling": model.coupling,
        "hparams": dict(model.hparams),
        "feature_set": prepared.feature_set,
        "levels": levels,
        "dataset": str(prepared.path.resolve()),
        "fingerprint": prepared.fingerprint,
        "best_epoch": max(state["best_epoch"]),  # the epoch of the last improvement kept
        "best_epoch_per_level": state["best_epoch"] if model.independent_levels else None,
        "epochs_run": state["epoch"],
        "train_seconds": seconds,
        "batch_size": batch_rows(cfg.trainer.batch_size, len(train[0])),
        "val_pinball": {f"{lv:g}": float(pinball[i].mean()) for i, lv in enumerate(levels)},
        "val_pinball_per_dim": {
            d: {f"{lv:g}": float(pinball[i, j]) for i, lv in enumerate(levels)}
            for j, d in enumerate(prepared.action_names)
        },
        "val_crossing_rate": crossing,
        # physical limits no quantile crosses (tailq.load caps every variant at them)
        "bounds": resolve_bounds(cfg.tail.get("bounds"), prepared.arrays("train")[1]),
        "bounds_from": "tail.bounds" if cfg.tail.get("bounds") is not None else "data",
        "refit_of": None if refit_of is None else str(refit_of.resolve()),
        "provenance": provenance(),
    }
    # evaluate scores a run with these both as trained and as "<name>+GPD" / "+conformal"
    try:
        summary["tail"] = (
            None
            if cfg.tail.name == "none"
            else fit_configured(  # on val: not
                best, *val, _vehicles(prepared, "val"), cfg.tail, int(cfg.trainer.seed)
            )
        )  # trained on
        summary["calibration"] = (
            None
            if calibration is None
            else fit_calibration(
                best,
                *calibration[:2],
                levels,
                prepared.feature_names,
                int(cfg.calibrate.bins),
                str(cfg.calibrate.by),
                units=calibration[2],
            )
        )
    except TailqError as err:
        raise TailqError(
            f"{err}. {run_dir} keeps its training: `tailq train resume={run_dir}"
            " tail.<key>=... calibrate.bins=...` fits other settings onto a copy"
            " of it without retraining"
        ) from None
    for j, sides in enumerate((summary["tail"] or {}).get("dims", [])):
        print(
            f"note: tail=gpd, {prepared.action_names[j]}: "
            + "; ".join(
                f"{side['rate']:.4g} of the validation rows lie beyond the model's"
                f" {summary['tail'][key]:g} quantile (nominal {side['nominal']:g})"
                for key, side in sides.items()
            )
            + "; the tails extrapolate from these",
            flush=True,
        )
    own = [k for k, v in ((summary["tail"] or {}).get("tails") or {}).items() if v == "base"]
    if own:
        print(
            f"note: tail=gpd: the {' and '.join(own)} tail beyond the threshold is the model's"
            " own (no worse than the GPD on the held-out rows; summary.json tail.choice)",
            flush=True,
        )
    atomic_write_json(run_dir / "summary.json", summary)
    console().print(
        f"{summary['name']} on {prepared.feature_set}: best epoch"
        f" {summary['best_epoch']} of {state['epoch']}, val pinball "
        + " ".join(f"{k}:{v:.4f}" for k, v in summary["val_pinball"].items())
    )
    return run_dir
