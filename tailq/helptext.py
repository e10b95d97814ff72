"""``tailq <sub> --help``: the subcommand's config groups, one line each, and its settings with
their defaults and the schema's comments (units), composed without importing any task."""

from __future__ import annotations

import ast
import functools
import inspect
import io
import tokenize

import yaml
from omegaconf import DictConfig, ListConfig, OmegaConf, open_dict

__all__ = ["GROUPS", "render"]

# user config group -> what it chooses (the internal groups schema/* and paths are left out)
GROUPS = {
    "data": "where the recordings come from: a format's files (data.root=DIR) or generated"
    " known-truth data",
    "features": "state features: 1d (dhw, thw, ttc_inv, v_ego, v_lead), 2d adds the lanes"
    " left and right",
    "split": "the train/val/test split: by vehicle or by recording",
    "balance": "oversample rare states of the train split (thw, ttc_inv), or none",
    "model": "the quantile model; its hyperparameters are model.hparams.*",
    "coupling": "a flow's transformer (model=anf or aqf) and its options",
    "quantiles": "the levels preset: the paper's, or more of them in the tails",
    "trainer": "optimiser, learning-rate schedule, early stopping, threads",
    "tail": "generalized Pareto tails beyond two threshold levels (gpd), or none",
    "calibrate": "split-conformal shifts of every level (conformal), or none",
    "method": "a named method of the paper's tables: model, coupling and hyperparameters",
    "experiment": "a sweep of the paper's tables (with -m)",
}


def render(name: str, summary: str, overrides: list[str]) -> str:
    """The help of ``tailq <name> [overrides] --help``.

    Example:
        >>> text = render("train", "fit a model", ["model=aqf"])
        >>> "anf, aqf*, dgp, qr" in text, "schema" in text, "n_alpha: 16" in text
        (True, False, True)
    """
    from hydra import compose, initialize_config_dir

    from tailq import config

    config.register(name)
    with initialize_config_dir(config_dir=str(config.CONF_DIR), version_base="1.3"):
        cfg = compose(config_name=name, overrides=overrides, return_hydra_config=True)
    choices = dict(cfg.hydra.runtime.choices)
    with open_dict(cfg):
        del cfg["hydra"]
    groups = _groups(name)
    if "model" in cfg and not _takes_transformer(str(cfg.model.kind)):
        groups.remove("coupling")  # a QR or DGP run reads no transformer
        with open_dict(cfg):
            del cfg["coupling"]
    width = max(map(len, groups), default=0)
    lines = [
        f"usage: tailq {name} [key=value ...] [group=option ...] [-m] [--cfg job] [--help]",
        f"{summary}.",
    ]
    if groups:
        lines += ["", "Config groups (group=option), the option in use marked *:"]
    for group in groups:
        options = ", ".join(f"{o}*" if o == choices.get(group) else o for o in _options(group))
        lines.append(f"  {group.ljust(width)}  {GROUPS.get(group, '')}")
        lines.append(f"  {''.ljust(width)}  {options}")
    lines += ["", "Settings (key=value) and their defaults:", ""]
    lines += _settings(cfg, "")
    lines += [
        "",
        f"`tailq {name} --cfg job` prints the composed config; a config group's option"
        f" sets its keys, e.g. `tailq {name} group=option key=value`.",
    ]
    return "\n".join(lines)


def _groups(name: str) -> list[str]:
    """The user groups of a subcommand: those its primary config's defaults list chooses."""
    from tailq.config import CONF_DIR

    primary = yaml.safe_load((CONF_DIR / f"{name}.yaml").read_text(encoding="utf-8"))
    return [
        group
        for entry in primary.get("defaults", [])
        if isinstance(entry, dict)
        for group in entry
        if group in GROUPS
    ]


def _options(group: str) -> list[str]:
    from hydra.core.config_store import ConfigStore

    from tailq.config import CONF_DIR

    files = {p.stem for p in (CONF_DIR / group).glob("*.yaml")}
    stored = (
        {n.removesuffix(".yaml") for n in ConfigStore.instance().list(group)}
        if (group in ConfigStore.instance().repo)
        else set()
    )
    return sorted(files | stored)


def _takes_transformer(kind: str) -> bool:
    from tailq.models.catalog import model_specs
    from tailq.models.options import NOT_HPARAMS

    spec = model_specs(frozenset(NOT_HPARAMS)).get(kind)
    return spec is None or "transformer" in spec.parameters


def _settings(node: DictConfig, indent: str) -> list[str]:
    schema = OmegaConf.get_type(node)
    notes = _comments(schema) if isinstance(schema, type) else {}
    lines = []
    for key in node:
        above, after = notes.get(str(key), ((), ""))
        lines += [f"{indent}# {text}" for text in above]
        child = node._get_node(key)
        if isinstance(child, DictConfig) and not child._is_missing() and len(child):
            lines.append(f"{indent}{key}:{f'  # {after}' if after else ''}")
            lines += _settings(child, indent + "  ")
            continue
        value = (
            OmegaConf.to_container(child, resolve=False)
            if isinstance(child, DictConfig | ListConfig)
            else child._value()
        )
        text = yaml.safe_dump(value, default_flow_style=True, width=10**6).strip()
        text = text.removesuffix("\n...").strip()
        lines.append(f"{indent}{key}: {text}{f'  # {after}' if after else ''}")
    return lines


def _comments(schema: type) -> dict[str, tuple[tuple[str, ...], str]]:
    """Each field's comments in the schema's source (and its bases'): the lines just above
    it, and the one after it on its own lines. A schema made at run time has none."""
    notes: dict[str, tuple[tuple[str, ...], str]] = {}
    for klass in reversed(schema.__mro__[:-1]):
        try:
            filename = inspect.getsourcefile(klass)
        except TypeError:  # a built-in base
            continue
        if filename is not None:
            notes.update(_source_notes(filename).get(klass.__qualname__, {}))
    return notes


@functools.cache
def _source_notes(filename: str) -> dict[str, dict[str, tuple[tuple[str, ...], str]]]:
    """The field comments of every class in one source file, by qualified name: the file is
    read, tokenized and parsed once (``inspect.getsource`` parses it again for each class)."""
    with tokenize.open(filename) as f:
        source = f.read()
    comments = {
        tok.start[0]: tok.string.lstrip("#").strip()
        for tok in tokenize.generate_tokens(io.StringIO(source).readline)
        if tok.type == tokenize.COMMENT
    }
    lines = source.splitlines()
    classes: dict[str, dict[str, tuple[tuple[str, ...], str]]] = {}

    def visit(body: list[ast.stmt], prefix: str) -> None:
        for node in body:
            if isinstance(node, ast.ClassDef):
                classes[prefix + node.name] = _field_notes(node, comments, lines)
                visit(node.body, f"{prefix}{node.name}.")
            elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                visit(node.body, f"{prefix}{node.name}.<locals>.")

    visit(ast.parse(source).body, "")
    return classes


def _field_notes(
    cls: ast.ClassDef, comments: dict[int, str], lines: list[str]
) -> dict[str, tuple[tuple[str, ...], str]]:
    notes = {}
    for field in cls.body:
        if not isinstance(field, ast.AnnAssign) or not isinstance(field.target, ast.Name):
            continue
        after = " ".join(
            comments[n] for n in range(field.lineno, field.end_lineno + 1) if n in comments
        )
        above, n = [], field.lineno - 1
        while n in comments and lines[n - 1].lstrip().startswith("#"):
            above.insert(0, comments[n])
            n -= 1
        notes[field.target.id] = (tuple(above), after)
    return notes
