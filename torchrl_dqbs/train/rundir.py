"""The run directory: lock, checkpoint, ``eval.csv``, logger scalars, fingerprint, provenance.

What a run directory holds and what resuming trusts (docs/training.md, "The run directory"):

- ``.lock``: held (``flock``) by the process training there; a second one is refused.
- ``eval.csv``: one row per evaluation, appended and fsynced as it is made.
- ``checkpoint/``: a :class:`torchrl.checkpoint.Checkpoint` of state_dicts (``torch.load`` with
  ``weights_only=True``: tensors and plain containers, no code) and plain JSON (counters, the
  envs' states, the config's fingerprint), with ``SHA256SUMS`` over every file. It is written
  beside the old one, fsynced, and swapped in by renames.
- ``provenance.json``: per start of the run, the host, the library versions and the mode.

A run directory holding a link is refused before any work, and every file the trainer writes
is opened with ``O_NOFOLLOW`` (:func:`write_file`): nothing is written outside it. A checkpoint
carries every ``eval.csv`` row, so resuming rewrites ``eval.csv`` whatever damage it holds.

Resuming first checks that the checkpoint holds exactly the files of one (no other file, no
link), that every checksum matches and that its config is this run's, and only then reads the
payloads: a damaged or crafted checkpoint is refused with one line, and nothing in it runs.

Application module: imports torch/tensordict/torchrl and the ``train`` extra.
"""

from __future__ import annotations

import csv
import errno
import fcntl
import hashlib
import importlib.metadata
import io
import json
import os
import pickle
import platform
import re
import shutil
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict
from torchrl.checkpoint import Checkpoint, CheckpointError, StateDictCheckpointAdapter
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs.transforms import MultiStepTransform
from torchrl.record.loggers import get_logger

from torchrl_dqbs import _compat
from torchrl_dqbs.train.schema import ConfigError

EVAL_COLUMNS = ["episode", "frames", "return", "return_smoothed", "wall_s"]
CHECKPOINT = "checkpoint"
SUMS = "SHA256SUMS"
# The only payload files a checkpoint holds: torch state_dicts and JSON values (torchrl.checkpoint's
# names). A "state" directory, an archive or anything else would take another loader.
_PAYLOADS = ("state.pt", "value.json")


class CheckpointWriteError(OSError):
    """A checkpoint could not be written (e.g. a full disk): the last complete one is kept."""


# -- lock and directory -----------------------------------------------------------


def open_run_dir(run_dir: Path) -> int:
    """Creates ``run_dir`` if needed, refuses one holding a link (:func:`refuse_links`), takes
    its lock and removes the staging directories a killed checkpoint write left; returns the
    lock's descriptor (held until the process ends or it is closed). One line of ConfigError
    where any of it fails."""
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        refuse_links(run_dir)
        fd = os.open(run_dir / ".lock", os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
    except OSError as err:
        raise ConfigError(f"cannot write to the run directory {run_dir}: {err.strerror}.") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise ConfigError(
            f"another process is training in {run_dir}: wait for it to finish, or use another "
            "hydra.run.dir."
        ) from None
    for path in run_dir.iterdir():  # only names this trainer's checkpoint writes make
        if _STAGING.fullmatch(path.name) and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
    return fd


# checkpoint.tmp/ and the directories torchrl.checkpoint stages a save in beside it
_STAGING = re.compile(rf"{CHECKPOINT}\.tmp|\.{CHECKPOINT}\.tmp\.(stage|backup)-[0-9a-f]{{32}}")


def refuse_links(run_dir: Path) -> None:
    """A one-line ConfigError where ``run_dir`` holds a link anywhere below it (but in wandb's
    own ``wandb/``, which links its files itself): the trainer would write through it, outside
    the run directory."""
    for root, dirs, files in os.walk(run_dir):
        dirs[:] = [d for d in dirs if d != "wandb"]
        for name in (*dirs, *files):
            if os.path.islink(os.path.join(root, name)):
                link = Path(root, name)
                raise ConfigError(
                    f"{link} is a link (to {os.readlink(link)}): the trainer writes only inside "
                    f"its run directory and never through links; remove it (nothing was written)."
                )


def write_file(path: Path, text: str, *, append: bool = False) -> None:
    """Writes (or appends) ``text`` to ``path`` and fsyncs it, never through a link
    (``O_NOFOLLOW``): every file of the run directory that the trainer writes is written so.
    A failed write (a full disk) raises its OSError with ``path`` as the filename."""
    mode = os.O_APPEND if append else os.O_TRUNC
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_NOFOLLOW | mode, 0o644)
    try:
        with os.fdopen(fd, "w", newline="") as file:
            file.write(text)
            file.flush()
            os.fsync(file.fileno())
    except OSError as err:  # a write's error names no file
        raise OSError(err.errno, err.strerror, str(path)) from None


def replace_file(path: Path, text: str) -> None:
    """Writes ``path`` whole or not at all: ``<path>.tmp``, fsynced, renamed over it; removed
    where it could not be written."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        write_file(tmp, text)
    except OSError:
        if not os.path.islink(tmp):  # a planted link is left to refuse_links to name
            tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)


def check_resume(cfg: DictConfig, run_dir: Path, has_checkpoint: bool) -> None:
    """Refuses a ``resume`` setting that does not fit what ``run_dir`` holds."""
    rows = _has_rows(run_dir / "eval.csv")
    if cfg.resume is True and not has_checkpoint:
        raise ConfigError(
            f"resume=true but {run_dir} holds no checkpoint: run without resume=true "
            "first, or point hydra.run.dir at the run to continue."
        )
    if cfg.resume is False and (has_checkpoint or rows):
        raise ConfigError(
            f"{run_dir} already holds a run: pass resume=true to continue it, or choose "
            "another directory with hydra.run.dir=... (nothing was overwritten)."
        )
    if cfg.resume == "auto" and rows and not has_checkpoint:
        raise ConfigError(
            f"{run_dir} holds eval.csv rows but no checkpoint to continue them from (it was "
            f"deleted, or never completed): delete {run_dir / 'eval.csv'} to train the run "
            "again from its start."
        )


def _has_rows(path: Path) -> bool:
    try:
        return bool(read_eval_rows(path))
    except ValueError:  # damaged: what it held may have been rows, which nothing overwrites
        return True


def checkpoint_dir(run_dir: Path) -> Path | None:
    for name in (CHECKPOINT, CHECKPOINT + ".old"):  # .old: a crash between two renames
        if (run_dir / name).is_dir():
            return run_dir / name
    return None


def remove_checkpoint(run_dir: Path) -> None:
    for suffix in (".tmp", "", ".old"):
        shutil.rmtree(run_dir / f"{CHECKPOINT}{suffix}", ignore_errors=True)


# -- fingerprint ----------------------------------------------------------------------


# Settings that do not change what a run computes: a checkpoint may resume under others. The
# env's and algo's facts for the report (torchrl_dqbs/train/report/catalog.py) are not settings either.
_RUN_ONLY_KEYS = ("resume", "progress", "logger")
_FACT_KEYS = ("env.random_return", "env.best_return", "algo.label", "algo.colour")


def fingerprint(cfg: DictConfig) -> dict:
    """What a checkpoint must have been written by to resume under ``cfg``."""
    config = OmegaConf.to_container(cfg, resolve=True)
    for key in _RUN_ONLY_KEYS:
        config.pop(key, None)
    for fact in _FACT_KEYS:
        group, _, key = fact.partition(".")
        config.get(group, {}).pop(key, None)
    return config


def _flat(tree: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


# -- the buffer as plain state -----------------------------------------------------------


def _is_segment_tree(value) -> bool:
    # torchrl's sum and min trees (its compiled extension) in a PrioritizedSampler's state_dict
    return type(value).__name__.endswith(("SegmentTreeFp32", "SegmentTreeFp64"))


def _plain(state):
    """``state`` with every segment tree and numpy scalar as a tensor (weights_only-loadable)."""
    if _is_segment_tree(state):
        return {"segment_tree": state[torch.arange(state.size)]}
    if isinstance(state, np.generic):  # e.g. a priority numpy computed: kept as that type
        return {"numpy_scalar": torch.from_numpy(np.asarray(state))}
    if isinstance(state, dict):
        out = type(state)((k, _plain(v)) for k, v in state.items())
        _compat.copy_state_dict_metadata(state, out)  # a module's state_dict: keep it
        return out
    if isinstance(state, (list, tuple)):
        return type(state)(_plain(v) for v in state)
    return state


def _unplain(state, template):
    """Inverse of :func:`_plain`: the trees are the ``template``'s (a fresh state_dict of the
    same buffer), filled with the saved values."""
    if isinstance(state, dict) and set(state) == {"segment_tree"}:
        if not _is_segment_tree(template) or template.size != state["segment_tree"].numel():
            raise ValueError("a sampler's tree does not fit this buffer")
        template[torch.arange(template.size)] = state["segment_tree"]
        return template
    if isinstance(state, dict) and set(state) == {"numpy_scalar"}:
        return state["numpy_scalar"].numpy()[()]
    if isinstance(state, dict):
        get = template.get if isinstance(template, dict) else lambda key: None
        out = type(state)((k, _unplain(v, get(k))) for k, v in state.items())
        _compat.copy_state_dict_metadata(state, out)
        return out
    if isinstance(state, (list, tuple)):
        templates = template if isinstance(template, (list, tuple)) else [None] * len(state)
        return type(state)(_unplain(v, t) for v, t in zip(state, templates))
    return state


_WINDOWS = "multistep_windows"


class BufferState:
    """A replay buffer's state through its public ``state_dict`` / ``load_state_dict``: storage,
    sampler, writer, transforms and generator, with the samplers' trees as tensors (never
    ``rb.dumps``'s memory maps, which a full disk turns into a SIGBUS, nor its pickles), and the
    steps each ``MultiStepTransform`` of its transforms holds across writes (outside its
    state_dict) as tensors."""

    def __init__(self, rb: TensorDictReplayBuffer):
        self.rb = rb
        self.multisteps = [m for m in rb.transform.modules() if isinstance(m, MultiStepTransform)]

    def state_dict(self) -> dict:
        windows = [_compat.multistep_window(m) for m in self.multisteps]
        return {
            **_plain(self.rb.state_dict()),
            _WINDOWS: [None if w is None else [list(w.batch_size), w.to_dict()] for w in windows],
        }

    def load_state_dict(self, state: dict) -> None:
        state = dict(state)
        windows = state.pop(_WINDOWS, [])
        self.rb.load_state_dict(_unplain(state, self.rb.state_dict()))
        for multistep, window in zip(self.multisteps, windows, strict=True):
            _compat.set_multistep_window(
                multistep, None if window is None else TensorDict(window[1], window[0])
            )
        storage = self.rb.storage
        if storage.device == "auto":  # TorchRL resolves "auto" at the first write only
            storage.device = _compat.storage_data(storage).device


# -- checkpoint ----------------------------------------------------------------------------


class _PlainStatePayload(StateDictCheckpointAdapter):
    """``state.pt``, loaded with ``weights_only=True``; one that holds any other object (a
    pickle) is refused naming the file, not with torch's advice to load it anyway."""

    def __init__(self):
        super().__init__("torch")

    def load(self, component, path: Path, **kwargs):
        try:
            return super().load(component, path, **kwargs)
        except pickle.UnpicklingError:
            raise _NotPlainState(path / self.state_torch) from None


class _NotPlainState(ValueError):
    def __init__(self, path: Path):
        super().__init__(path)
        self.path = path

    def reason(self, checkpoint: Path) -> str:
        return (
            f"{os.path.relpath(self.path, checkpoint)} is not plain tensors and state: it holds "
            "other pickled objects, which could run code, so it is not loaded"
        )


def _components(learner, rb: TensorDictReplayBuffer, run: dict) -> Checkpoint:
    torch_payload = _PlainStatePayload()
    checkpoint = Checkpoint()
    checkpoint.register("learner", learner, adapter=torch_payload)
    checkpoint.register("buffer", BufferState(rb), adapter=torch_payload)
    checkpoint.register("run", run)  # JSON: counters, the envs' states
    return checkpoint


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def save_checkpoint(
    run_dir: Path, cfg: DictConfig, learner, rb: TensorDictReplayBuffer, run: dict
) -> None:
    """Writes a complete checkpoint beside the old one, fsyncs it, then swaps them. A failed
    write (a full disk) raises :class:`CheckpointWriteError` and keeps the old one."""
    tmp, final, old = (run_dir / f"{CHECKPOINT}{s}" for s in (".tmp", "", ".old"))
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        _components(learner, rb, run).save(tmp, metadata={"config": fingerprint(cfg)})
        files = sorted(p for p in tmp.rglob("*") if p.is_file())
        sums = "".join(f"{_sha256(p)}  {p.relative_to(tmp).as_posix()}\n" for p in files)
        write_file(tmp / SUMS, sums)
        for path in [*files, tmp / SUMS, *(p for p in tmp.rglob("*") if p.is_dir()), tmp]:
            _fsync(path)
    except (OSError, RuntimeError) as err:  # torch.save reports a failed write as RuntimeError
        shutil.rmtree(tmp, ignore_errors=True)
        raise CheckpointWriteError(
            getattr(err, "errno", None) or errno.EIO,
            f"could not write a checkpoint ({getattr(err, 'strerror', None) or err})",
            str(tmp),
        ) from None
    if final.exists():
        shutil.rmtree(old, ignore_errors=True)
        os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)
    _fsync(run_dir)


def _verify(checkpoint: Path) -> None:
    """Raises ValueError unless ``checkpoint`` holds exactly the files its SHA256SUMS lists, each
    a plain file with a matching checksum, and payloads of the two plain kinds only."""
    found = set()
    for path in checkpoint.rglob("*"):
        if path.is_symlink():
            raise ValueError(f"{path.relative_to(checkpoint)} is a link")
        if path.is_file():
            found.add(path.relative_to(checkpoint).as_posix())
    if SUMS not in found:
        raise ValueError(f"it has no {SUMS} (a checkpoint of an older trainer holds pickles)")
    listed = {}
    for line in (checkpoint / SUMS).read_text().splitlines():
        digest, _, name = line.partition("  ")
        listed[name] = digest
    if found - {SUMS} != set(listed):
        raise ValueError(f"its files differ from {SUMS}'s: {sorted(found ^ set(listed) - {SUMS})}")
    for name, digest in listed.items():
        if name != "manifest.json" and not (
            name.startswith("components/") and name.endswith(_PAYLOADS)
        ):
            raise ValueError(f"{name} is not a file a checkpoint holds")
        if _sha256(checkpoint / name) != digest:
            raise ValueError(f"{name} does not match its checksum")


def refuse(checkpoint: Path, err: Exception) -> ConfigError:
    if isinstance(err, CheckpointError) and isinstance(err.__cause__, _NotPlainState):
        reason = err.__cause__.reason(checkpoint)  # not torchrl.checkpoint's wrapper's text
    else:  # the first line, cut, its control characters escaped: it may quote a crafted file
        reason = f"{type(err).__name__}: {(str(err).splitlines() or [''])[0][:200]}"
        reason = "".join(c if c.isprintable() else ascii(c)[1:-1] for c in reason)
    return ConfigError(
        f"the checkpoint {checkpoint} is damaged or not this trainer's ({reason}): refusing to "
        f"train on it; delete {checkpoint} to start the run afresh."
    )


# and "rows", which an earlier trainer's record lacks (loop.py reads them from eval.csv then)
_RECORD = ("seeds", "progress", "running", "iterations", "wall_s", "envs", "pending")


def read_run_record(cfg: DictConfig, run_dir: Path) -> dict | None:
    """The run record (seeds, counters, the envs' states) of the checkpoint to resume from,
    or None where there is none (or ``resume=false``). Refuses, with one line, a checkpoint that
    is damaged, crafted, or written by another config, before it reads any payload."""
    checkpoint = checkpoint_dir(run_dir) if cfg.resume else None
    if checkpoint is None:
        return None
    try:
        _verify(checkpoint)
        saved = Checkpoint.manifest(checkpoint)["metadata"].get("config", {})
    except (OSError, ValueError, CheckpointError, KeyError, TypeError, AttributeError) as err:
        raise refuse(checkpoint, err) from None
    now = fingerprint(cfg)
    # a key absent from the saved config is null there: a key a later trainer added, whose
    # null is what the earlier trainer did, does not refuse an earlier checkpoint
    changed = sorted(
        k for k in set(_flat(saved)) | set(_flat(now)) if _flat(saved).get(k) != _flat(now).get(k)
    )
    if changed:
        raise ConfigError(
            f"the checkpoint in {run_dir} was written by a different config "
            f"({', '.join(changed[:5])} differ); resume with the same settings, or use "
            "another hydra.run.dir."
        )
    run: dict = {}
    try:
        Checkpoint(run=run).load(checkpoint)
        if not set(_RECORD) <= set(run):
            raise ValueError(f"its run record lacks {sorted(set(_RECORD) - set(run))}")
    except Exception as err:  # whatever a record that passed its checksums does not fit
        raise refuse(checkpoint, err) from None
    return run


def load_checkpoint(run_dir: Path, learner, rb: TensorDictReplayBuffer) -> None:
    """Loads the checkpoint that :func:`read_run_record` read into ``learner`` and ``rb``."""
    checkpoint = checkpoint_dir(run_dir)
    try:
        _verify(checkpoint)  # again: the files are read now
        _components(learner, rb, {}).load(checkpoint, components=["learner", "buffer"])
    except Exception as err:  # whatever a payload that passed its checksums does not fit
        raise refuse(checkpoint, err) from None


# -- eval.csv, logger, provenance ------------------------------------------------------------


def _csv(rows: list[dict], header: bool) -> str:
    text = io.StringIO()
    writer = csv.DictWriter(text, EVAL_COLUMNS)
    if header:
        writer.writeheader()
    writer.writerows(rows)
    return text.getvalue()


def append_eval_row(path: Path, row: dict) -> None:
    write_file(path, _csv([row], header=not os.path.lexists(path)), append=True)


def read_eval_rows(path: Path) -> list[list]:
    """``eval.csv``'s rows as numbers (none without the file); a ValueError where it is not its
    header and rows of five numbers."""
    if not os.path.lexists(path):
        return []
    try:
        with open(path, newline="") as file:
            header, *rows = list(csv.reader(file)) or [EVAL_COLUMNS]
        if header != EVAL_COLUMNS or any(len(r) != len(EVAL_COLUMNS) for r in rows):
            raise ValueError
        return [[int(r[0]), int(r[1]), *map(float, r[2:])] for r in rows]
    except (ValueError, csv.Error):
        raise ValueError(f"{path} is damaged") from None


def write_eval_csv(path: Path, rows: list[list]) -> None:
    """``eval.csv`` as the rows (in ``EVAL_COLUMNS`` order) of the checkpoint a run resumes
    from, whatever a kill or damage left in it: the bytes of the uninterrupted run's."""
    if rows:
        replace_file(path, _csv([dict(zip(EVAL_COLUMNS, r)) for r in rows], header=True))
    elif os.path.lexists(path):
        path.unlink()


def truncate_scalars(run_dir: Path, before: int, logger) -> None:
    """Drops the logger's scalars logged at steps (frame counts) from ``before`` on, logged after
    the checkpoint: a resumed run logs them again. CSV: the rows go; a file that is not rows of
    ``step,value`` is refused in one line. TensorBoard: a restart event at ``before``, which
    TensorBoard reads as the purge of every later event (what ``SummaryWriter(purge_step=...)``
    writes). wandb keeps its history."""
    for path in (run_dir / "train" / "scalars").rglob("*.csv"):
        lines = path.read_bytes().splitlines(keepends=True) if before else []
        try:
            lines = [line for line in lines if _step(line) < before]
        except ValueError:
            raise ConfigError(
                f"{path} is damaged (not lines of step,value): repair or delete it to resume "
                "(eval.csv is rebuilt from the checkpoint)."
            ) from None
        replace_file(path, b"".join(lines).decode())
    writer = getattr(logger, "experiment", None)  # TorchRL's TensorboardLogger: a SummaryWriter
    if before and getattr(writer, "file_writer", None) is not None:
        from tensorboard.compat.proto.event_pb2 import Event, SessionLog

        restart = SessionLog(status=SessionLog.START)
        writer.file_writer.add_event(Event(step=before, session_log=restart))


def _step(line: bytes) -> int:
    step, value = line.decode("ascii").split(",")
    float(value)
    if not value.endswith("\n"):
        raise ValueError(line)
    return int(step)


def make_logger(cfg: DictConfig, run_dir: Path):
    kwargs = {}
    if cfg.logger.backend == "wandb":
        kwargs = {"wandb_kwargs": {"offline": True, "project": cfg.logger.project}}
    try:
        return get_logger(cfg.logger.backend, str(run_dir), "train", **kwargs)
    except ImportError as err:
        raise ConfigError(
            f"logger={cfg.logger.backend} needs a package that is not installed ({err}); "
            'install it with pip install -e ".[loggers]" or use logger=csv.'
        ) from None


# The instruction-set features that torch's and MKL's CPU kernels are picked by.
_KERNEL_FEATURES = (
    "sse4_2", "avx", "avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "avx512_fp16", "amx_tile"
)  # fmt: skip


def _cpu() -> dict:
    """The CPU's model name, family/model/stepping and kernel features (/proc/cpuinfo's first
    processor; a virtual machine's model name alone may not tell two hosts apart)."""
    fields = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if not line.strip() and fields:
                break  # the end of the first processor's block
            key, _, value = line.partition(":")
            fields.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    flags = set(fields.get("flags", "").split())
    ids = [f"{key} {fields[key]}" for key in ("cpu family", "model", "stepping") if key in fields]
    return {
        "cpu": fields.get("model name") or platform.processor() or platform.machine(),
        "cpu_id": " ".join(ids) or None,
        "cpu_features": [feature for feature in _KERNEL_FEATURES if feature in flags],
    }


def provenance(mode: str, episode: int) -> dict:
    """Where and with what this (re)start of a run is computed: results reproduce row for row
    only on the same CPU kernels (docs/design.md, "What reproduces where")."""
    versions = {}
    for package in ("torchrl-dqbs", "torchrl", "tensordict", "gymnasium", "numpy", "hydra-core"):
        try:
            versions[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            versions[package] = None
    return {
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "from_episode": episode,
        "mode": mode,
        **_cpu(),
        "machine": platform.machine(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "torch_cuda": torch.version.cuda,
        "threads": torch.get_num_threads(),
        "versions": versions,
    }


def record_provenance(run_dir: Path, entry: dict) -> None:
    """Appends ``entry`` to the run directory's ``provenance.json``, one entry per start."""
    path = run_dir / "provenance.json"
    try:
        entries = json.loads(path.read_text()) if path.exists() else []
    except (OSError, ValueError):
        entries = []  # the record of earlier starts is informative only
    entries = entries if isinstance(entries, list) else []
    replace_file(path, json.dumps([*entries, entry], indent=2) + "\n")
