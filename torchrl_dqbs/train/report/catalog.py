"""Facts about the envs, the algorithms and the evaluation, read by config name from the
trainer's Hydra config directory (the package data ``torchrl_dqbs.conf``, the checkout's
``conf/``), so that they also serve run directories whose saved config predates a fact:

- ``conf/env/<name>.yaml``: ``id`` (the gymnasium id, the env's label), ``episodes`` (the
  default length), ``random_return`` (a uniformly random policy's measured evaluation return:
  ``mean``, its 95% ``ci``, ``episodes``) and ``best_return`` (``value`` and ``source``; null
  where not known exactly);
- ``conf/algo/<name>.yaml``: ``label`` and ``colour`` (matplotlib's);
- ``conf/config.yaml``: ``eval.seed_offset`` (the evaluation env of seed s is seeded s + offset).
"""

from __future__ import annotations

import functools
from importlib.resources import files
from pathlib import Path
from typing import Any, NamedTuple

CONF_DIR = Path(files("torchrl_dqbs.conf"))


class CatalogError(ValueError):
    """A fact file in ``conf/`` is missing or malformed (one line: which file, what is wrong)."""


class Env(NamedTuple):
    name: str
    id: str
    episodes: int
    #: (mean, ci_low, ci_high, episodes) of a uniformly random policy, or None (not measured)
    random_return: tuple[float, float, float, int] | None
    best_return: float | None
    best_return_source: str | None


class Algo(NamedTuple):
    name: str
    label: str
    colour: str | None


def _load(path: Path) -> dict[str, Any]:
    import yaml

    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise CatalogError(f"cannot read {path}: {type(e).__name__}: {e}".splitlines()[0]) from None
    if not isinstance(data, dict):
        raise CatalogError(f"{path}: expected a mapping")
    return data


def _files(group: str) -> list[Path]:
    if found := sorted((CONF_DIR / group).glob("*.yaml")):
        return found
    raise CatalogError(
        f"no {group} files in {CONF_DIR / group}: the facts are read from the repository's "
        "conf/ beside train.py (run from a checkout, e.g. pip install -e .)"
    )


def _env(path: Path) -> Env:
    d = _load(path)
    try:
        rnd, best = d.get("random_return"), d.get("best_return")
        if rnd is not None:
            lo, hi = map(float, rnd["ci"])  # exactly two
            rnd = (float(rnd["mean"]), lo, hi, int(rnd["episodes"]))
        best = None if best is None else (float(best["value"]), str(best["source"]))
        return Env(str(d["name"]), str(d["id"]), int(d["episodes"]), rnd, *(best or (None, None)))
    except (KeyError, IndexError, TypeError, ValueError) as e:
        raise CatalogError(
            f"{path}: needs name, id, episodes; random_return as {{mean, ci: [low, high], "
            f"episodes}} and best_return as {{value, source}} or null ({type(e).__name__}: {e})"
        ) from None


@functools.cache
def envs() -> dict[str, Env]:
    """Every env of ``conf/env/``, by config name."""
    return {e.name: e for e in map(_env, _files("env"))}


@functools.cache
def algos() -> dict[str, Algo]:
    """Every algorithm of ``conf/algo/``, by config name."""
    out = {}
    for path in _files("algo"):
        d = _load(path)
        if "name" not in d or "label" not in d:
            raise CatalogError(f"{path}: needs name and label")
        colour = None if d.get("colour") is None else str(d["colour"])
        out[str(d["name"])] = Algo(str(d["name"]), str(d["label"]), colour)
    return out


@functools.cache
def eval_seed_offset() -> int:
    """``eval.seed_offset`` of ``conf/config.yaml``."""
    path = CONF_DIR / "config.yaml"
    try:
        return int(_load(path)["eval"]["seed_offset"])
    except (KeyError, TypeError, ValueError):
        raise CatalogError(f"{path}: needs an integer eval.seed_offset") from None
