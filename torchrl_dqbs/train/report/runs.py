"""Run directories -> rows: discovery, loading, the run table, and how runs group into cells
(env x buffer x algo, plus the ablation keys a sweep varied, :func:`swept_keys`)."""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml
from omegaconf import ListConfig, OmegaConf

from torchrl_dqbs.train.report import catalog

#: Config keys (dotted) of the ablations; a sweep "swept" those that vary in a cell.
#: ``episodes`` is included so that runs of different lengths are never averaged together.
ABLATION_KEYS = tuple(
    "backward_steps buffer.size buffer.alpha buffer.beta lr episodes frame_budget".split()
)
CELL_KEYS = ("env", "buffer", "algo")
EVAL_COLUMNS = ("episode", "frames", "return", "return_smoothed", "wall_s")
#: column -> dotted config key; ``frame_budget`` is the config's ``frames`` (null: none), as
#: ``frames`` is eval.csv's; ``eval_gamma`` the evaluation returns' discount
_CONFIG_PATHS = {"env": "env.name", "buffer": "buffer.name", "algo": "algo.name", "seed": "seed"}
_CONFIG_PATHS |= {"episodes": "episodes", "frame_budget": "frames", "eval_gamma": "eval.gamma"}
_CONFIG_PATHS |= {k: k for k in ABLATION_KEYS[:5]}
RUN_COLUMNS = ("run_dir", "status", "reason", *_CONFIG_PATHS, "overrides")
#: The envs, buffers and algorithms in the order of the tables and figures; others by name after.
ORDER = "cartpole acrobot mountaincar random prioritized paper_prioritized".split()
ORDER += "dqn backward_dqn multibatch_dqn dqbs".split()


class ReportError(Exception):
    """Bad input for the report (reported as one line, exit code 2)."""


def discover_runs(dirs: Iterable[str | os.PathLike]) -> list[Path]:
    """Every directory under ``dirs`` (the dirs included) holding ``.hydra/config.yaml``, but
    not a job of ``seed=[...]`` lanes that did not fail (its ``seed=<s>/`` lanes are the runs);
    sorted naturally, duplicates removed. :class:`ReportError` for a path without runs."""
    found: dict[Path, Path] = {}  # resolved (to drop duplicates) -> as given (for the tables)
    for d in dirs:
        root, here = Path(d), []
        if not root.is_dir():
            raise ReportError(f"{'not a directory' if root.exists() else 'no such directory'}: {d}")
        for cur, subdirs, _ in os.walk(root):
            cfg = Path(cur) / ".hydra" / "config.yaml"
            if cfg.is_file() and ((Path(cur) / "FAILED").exists() or not _seed_is_list(cfg)):
                here.append(Path(cur))
            subdirs[:] = sorted(s for s in subdirs if not s.startswith("."))
        if not here:
            raise ReportError(f"no run directories (holding .hydra/config.yaml) under: {d}")
        for p in here:
            found.setdefault(p.resolve(), p)
    natural = lambda p: [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", str(p))]  # noqa: E731
    return sorted(found.values(), key=natural)


def _seed_is_list(cfg: Path) -> bool:
    try:
        return isinstance(OmegaConf.load(cfg).get("seed"), ListConfig)
    except Exception:  # noqa: BLE001 - an unreadable config is reported as a failed run
        return False


def _normalize(v: Any) -> Any:
    """Config value -> hashable scalar: numeric strings (``"1e5"``) become numbers, integral
    floats ints, lists and nodes their string."""
    if v is None or isinstance(v, bool):
        return v
    if isinstance(v, (int, float, np.integer, np.floating)):
        f = float(v)
        return int(f) if f.is_integer() and abs(f) < 1e15 else f
    if isinstance(v, str):
        for conv in (int, float):
            try:
                return _normalize(conv(v.strip()))
            except ValueError:
                pass
        return v.strip()
    if isinstance(v, ListConfig):  # e.g. the seeds of a lanes job: [1, 2]
        return str(OmegaConf.to_container(v, resolve=False))
    return OmegaConf.to_yaml(v, resolve=False).strip() if OmegaConf.is_config(v) else str(v)


def _first_line(text: str) -> str:
    return next((line.strip() for line in text.splitlines() if line.strip()), "")


def _read_config(run_dir: Path, paths: dict[str, str]) -> tuple[dict[str, Any], str | None]:
    try:
        cfg = OmegaConf.load(run_dir / ".hydra" / "config.yaml")
    except Exception as e:  # noqa: BLE001 - any parse error makes the run unreadable
        return {}, f"unreadable .hydra/config.yaml: {type(e).__name__}: {_first_line(str(e))}"
    out = {}
    for col, path in paths.items():
        try:
            v = OmegaConf.select(cfg, path, default=None, throw_on_resolution_failure=False)
        except Exception:  # noqa: BLE001
            v = None
        out[col] = _normalize(v)
    return out, None


def _read_overrides(run_dir: Path) -> str:
    try:
        items = yaml.safe_load((run_dir / ".hydra" / "overrides.yaml").read_text()) or []
    except Exception:  # noqa: BLE001 - overrides are informative only
        return ""
    return " ".join(map(str, items)) if isinstance(items, list) else str(items)


def _read_failed(run_dir: Path) -> str | None:
    try:
        text = (run_dir / "FAILED").read_text(errors="replace")
    except FileNotFoundError:
        return None
    except OSError as e:
        return f"(FAILED file unreadable: {e})"
    return _first_line(text) or "(FAILED file is empty)"


def _read_eval(run_dir: Path) -> tuple[pd.DataFrame | None, str | None]:
    """The valid evaluation rows (by episode; a repeated episode keeps the last) and the
    problem, if any."""
    p = run_dir / "eval.csv"
    if not p.is_file():
        return None, "no eval.csv"
    try:
        ev = pd.read_csv(p)
    except pd.errors.EmptyDataError:
        return None, "eval.csv is empty"
    except Exception as e:  # noqa: BLE001
        return None, f"eval.csv unreadable: {type(e).__name__}: {_first_line(str(e))}"
    ev.columns = [str(c).strip() for c in ev.columns]
    if missing := [c for c in ("episode", "return_smoothed") if c not in ev.columns]:
        return None, f"eval.csv lacks column(s) {', '.join(missing)}"
    ev = ev.reindex(columns=list(EVAL_COLUMNS)).apply(pd.to_numeric, errors="coerce")
    ev = ev.dropna(subset=["episode", "return_smoothed"])  # e.g. a half-written last line
    if ev.empty:
        return None, "eval.csv has no evaluation rows"
    ev["episode"] = ev["episode"].astype(int)
    return ev.drop_duplicates("episode", keep="last").sort_values("episode"), None


def _status(info: dict, cfg_err, ev, ev_err, failed) -> tuple[str, str]:
    """complete | incomplete | failed, and why: complete iff the last evaluation is at the
    configured ``episodes`` or later, or has spent the frame budget ``frames``."""
    if cfg_err:
        return "failed", cfg_err
    if absent := [_CONFIG_PATHS[c] for c in CELL_KEYS if info.get(c) is None]:
        return "failed", f"config lacks {', '.join(absent)}"
    if ev_err:
        return ("failed" if failed or ev_err == "no eval.csv" else "incomplete"), ev_err
    last, episodes, budget = int(ev["episode"].iloc[-1]), info["episodes"], info["frame_budget"]
    if not isinstance(episodes, (int, float)):
        return "incomplete", "config lacks a numeric episodes"
    spent = isinstance(budget, (int, float)) and ev["frames"].iloc[-1] >= budget
    if last < episodes and not spent:
        why = f"last evaluation at episode {last} of {int(episodes)}"
        return "failed" if failed else "incomplete", why
    return "complete", ""


def load_run(run_dir: str | os.PathLike, keys: Sequence[str] = ()) -> pd.DataFrame:
    """One run directory -> its evaluation rows, each with the run's config columns (and any
    extra dotted ``keys``), ``run_dir``, ``status`` (complete | incomplete | failed) and
    ``reason``; one row of NaN evaluation fields where it has no readable evaluation."""
    run_dir = Path(run_dir)
    paths = {**_CONFIG_PATHS, **{k: k for k in keys if k not in _CONFIG_PATHS}}
    info, cfg_err = _read_config(run_dir, paths)
    ev, ev_err = _read_eval(run_dir)
    failed = _read_failed(run_dir)
    status, reason = _status(info, cfg_err, ev, ev_err, failed)
    if failed is not None:
        done = status == "complete"
        reason = (
            f"complete, but a FAILED file says: {failed}" if done else f"{reason}; FAILED: {failed}"
        )
    meta = {"run_dir": str(run_dir), "status": status, "reason": reason}
    meta |= {c: info.get(c) for c in paths} | {"overrides": _read_overrides(run_dir)}
    ev = pd.DataFrame({c: [np.nan] for c in EVAL_COLUMNS}) if ev is None else ev
    rows = pd.DataFrame({c: pd.Series([v] * len(ev), dtype=object) for c, v in meta.items()})
    cols = [c for c in RUN_COLUMNS if c in meta] + [c for c in meta if c not in RUN_COLUMNS]
    return pd.concat([rows[cols], ev.reset_index(drop=True)], axis=1)


def load_runs(dirs, keys: Sequence[str] = ()) -> pd.DataFrame:
    """Every run under ``dirs`` (a path or several) -> one row per evaluation (:func:`load_run`)."""
    dirs = [dirs] if isinstance(dirs, (str, os.PathLike)) else dirs
    df = pd.concat([load_run(p, keys) for p in discover_runs(dirs)], ignore_index=True)
    for c in ("episode", "frames"):
        df[c] = df[c].astype("Int64") if df[c].isna().any() else df[c].astype(int)
    return df


def in_budget(df: pd.DataFrame) -> pd.DataFrame:
    """Complete runs' evaluations up to the configured ``episodes``."""
    d = df[(df["status"] == "complete") & df["episode"].notna()]
    return d[d["episode"].astype(float) <= d["episodes"].astype(float)]


def run_table(df: pd.DataFrame) -> pd.DataFrame:
    """One row per run: its keys, status, reason, ``n_evals``, ``final`` (the last
    ``return_smoothed`` within the configured episodes) and ``auc`` (the mean of
    ``return_smoothed`` over those evaluations); NaN for runs that are not complete."""
    runs = df.drop_duplicates("run_dir").drop(columns=list(EVAL_COLUMNS)).set_index("run_dir")
    g = in_budget(df).sort_values(["run_dir", "episode"]).groupby("run_dir")["return_smoothed"]
    runs["n_evals"] = g.size().reindex(runs.index).fillna(0).astype(int)
    runs["final"] = g.last().reindex(runs.index).astype(float)
    runs["auc"] = g.mean().reindex(runs.index).astype(float)
    return runs.reset_index()


def hashable(v: Any) -> Any:
    return None if v is None or (isinstance(v, float) and math.isnan(v)) else v


def swept_keys(df: pd.DataFrame, candidates: Sequence[str] = ABLATION_KEYS) -> list[str]:
    """The candidate keys whose value varies inside at least one env x buffer x algo cell
    (over all runs with a readable config, failed ones included)."""
    runs = df.drop_duplicates("run_dir").dropna(subset=list(CELL_KEYS))
    cells = runs.groupby(list(CELL_KEYS))
    return [k for k in candidates if k in runs and (cells[k].nunique(dropna=False) > 1).any()]


def order_key(value: Any) -> tuple:
    """Sort key of an env, buffer or algo name: :data:`ORDER`'s, then the rest by name."""
    return (0, ORDER.index(value), "") if value in ORDER else (1, 0, str(value))


def value_key(v: Any) -> tuple:
    """Sort key of a config value: numbers, then strings, then missing."""
    v = hashable(v)
    if v is None:
        return (2, 0.0, "")
    numeric = isinstance(v, (int, float)) and not isinstance(v, bool)
    return (0, float(v), "") if numeric else (1, 0.0, str(v))


def group_key(row: Sequence) -> tuple:
    """Sort key of a group (env, buffer, algo, *swept values)."""
    return (*map(order_key, row[:3]), *map(value_key, row[3:]))


def resolve_group_by(df: pd.DataFrame, group_by: Sequence[str] | None) -> list[str]:
    """The keys besides env x buffer x algo: the swept keys, or ``group_by`` (checked)."""
    if group_by is None:
        return swept_keys(df)
    extra = list(dict.fromkeys(k for k in group_by if k not in CELL_KEYS))
    if missing := [k for k in extra if k not in df.columns]:
        raise ReportError(
            f"--group-by key(s) not loaded: {', '.join(missing)} (pass them to load_runs(..., keys=...))"
        )
    if absent := [k for k in extra if df[k].map(hashable).isna().all()]:
        raise ReportError(f"--group-by key(s) in no run's config: {', '.join(absent)}")
    return extra


def env_label(env: Any) -> str:
    """An env's gymnasium id (``conf/env/<env>.yaml``), else its name as given."""
    return getattr(catalog.envs().get(env), "id", str(env))


def algo_label(algo: Any) -> str:
    """An algorithm's ``label`` (``conf/algo/<algo>.yaml``), else its name as given."""
    return getattr(catalog.algos().get(algo), "label", str(algo))


def fmt_value(v: Any) -> str:
    """A config value in a table: ``-`` for none, ``%g`` for floats."""
    v = hashable(v)
    return "-" if v is None else f"{v:g}" if isinstance(v, float) else str(v)
