"""The run directory: checkpoints that run no code, damage refused, the lock, a full disk,
logger scalars trimmed on resume, the provenance record, links refused, a damaged eval.csv
rebuilt, staging directories removed, and SIGTERM/SIGINT checkpointing."""

from __future__ import annotations

import json
import os
import pickle
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from torchrl_dqbs.train import loop, rundir
from torchrl_dqbs.train.loop import train, train_lanes
from torchrl_dqbs.train.schema import ConfigError

ROOT = Path(__file__).resolve().parents[1]

SHORT = ["episodes=4", "eval.interval=2"]
KINDS = {
    "single": (train, ["buffer=prioritized", *SHORT]),
    "lanes": (train_lanes, ["seed=[1,2]", "buffer=prioritized", *SHORT]),
}


class Payload:
    """Unpickling it creates ``marker``: the code a crafted checkpoint would run."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


@pytest.fixture
def interrupted(config, interrupt_after_checkpoint):
    """``interrupted(kind, run_dir, checkpoints=1)``: a run of ``kind`` stopped right after its
    ``checkpoints``-th checkpoint (whose row is in it, not yet in eval.csv): (train function,
    args)."""

    def run(kind: str, run_dir: Path, checkpoints: int = 1) -> tuple:
        fit, args = KINDS[kind]
        interrupt_after_checkpoint(rundir, checkpoints)
        with pytest.raises(KeyboardInterrupt):
            fit(config(*args), run_dir)
        return fit, args

    return run


@pytest.mark.slow
@pytest.mark.parametrize("kind", list(KINDS))
def test_a_payload_in_any_checkpoint_file_is_refused_and_never_runs(
    kind, tmp_path, checkpoint_files, config, interrupted, reseal
):
    fit, args = interrupted(kind, tmp_path / "run")
    names = [p.relative_to(tmp_path / "run") for p in checkpoint_files(tmp_path / "run")]
    assert len(names) == 5  # manifest, SHA256SUMS, learner, buffer, run record
    planted = [*names, Path("checkpoint/buffer/prefetch.pkl")]  # a file of the old layout too
    for name in planted:
        run_dir = tmp_path / f"crafted-{name.name}"
        subprocess.run(["cp", "-a", str(tmp_path / "run"), str(run_dir)], check=True)
        marker = tmp_path / f"ran-{name.name}"
        target = run_dir / name
        target.parent.mkdir(parents=True, exist_ok=True)
        if target.suffix == ".pt":
            torch.save({"nets": Payload(marker)}, target)  # a real torch file, with a payload
        else:
            target.write_bytes(pickle.dumps(Payload(marker)))
        if name.name != rundir.SUMS:
            reseal(run_dir)  # the attacker's checksums match their files
        with pytest.raises(ConfigError, match="damaged or not this trainer's"):
            fit(config(*args, "resume=auto"), run_dir)
        assert not marker.exists(), name


@pytest.mark.parametrize("component", ["learner", "buffer"])
def test_a_pickled_object_in_a_state_file_is_refused_in_one_clean_line(
    component, tmp_path, config, interrupted, reseal
):
    """Naming the file and why; not torch's advice to load it anyway, nor its ANSI codes."""
    fit, args = interrupted("single", tmp_path)
    (state,) = (tmp_path / "checkpoint" / "components").glob(f"*-{component}/state.pt")
    torch.save({"nets": Payload(tmp_path / "ran")}, state)
    reseal(tmp_path)
    with pytest.raises(ConfigError) as refused:
        fit(config(*args, "resume=auto"), tmp_path)
    message = str(refused.value)
    assert message == (
        f"the checkpoint {tmp_path / 'checkpoint'} is damaged or not this trainer's "
        f"({state.relative_to(tmp_path / 'checkpoint')} is not plain tensors and state: it "
        "holds other pickled objects, which could run code, so it is not loaded): refusing to "
        f"train on it; delete {tmp_path / 'checkpoint'} to start the run afresh."
    )
    assert message.isprintable()  # one line, no escape codes
    assert not (tmp_path / "ran").exists()


def test_a_planted_file_is_named_with_its_control_characters_escaped(
    tmp_path, config, interrupted, reseal
):
    """A file name that would clear the user's terminal, were it printed as it is."""
    fit, args = interrupted("single", tmp_path)
    (tmp_path / "checkpoint" / "\x1b[2J\x1b[Hnotes").write_text("")
    reseal(tmp_path)
    with pytest.raises(ConfigError, match="damaged or not this trainer's") as refused:
        fit(config(*args, "resume=auto"), tmp_path)
    assert "(ValueError: \\x1b[2J\\x1b[Hnotes is not a file a checkpoint holds)" in str(
        refused.value
    )
    assert str(refused.value).isprintable()


def _progress_key(run):
    run["progress"][0]["unknown"] = 1


def _iterations_text(run):
    run["iterations"] = str(run["iterations"])


def _foreign_seeds(run):
    run["seeds"] = [99 for _ in run["seeds"]]


def _episode_past_the_end(run):
    run["progress"][0]["episode"] = 1000


def _env_attribute(run):
    run["envs"][0] = {"class": "TimeLimit", "attributes": {"step": 1}}


def _actions_text(run):
    run["envs"][0]["actions"] = "1,0"


@pytest.mark.parametrize("kind", list(KINDS))
@pytest.mark.parametrize(
    "craft",
    [
        _progress_key,
        _iterations_text,
        _foreign_seeds,
        _episode_past_the_end,
        _env_attribute,
        _actions_text,
    ],
)
def test_a_resealed_crafted_run_record_is_refused_in_one_line(
    kind, craft, tmp_path, config, interrupted, reseal
):
    """value.json with values of another type or range, its SHA256SUMS rewritten to match: a
    one-line refusal before anything is trained or written, no attribute set from it."""
    fit, args = interrupted(kind, tmp_path)
    (record,) = (tmp_path / "checkpoint" / "components").glob("*-run/value.json")
    run = json.loads(record.read_text())
    craft(run)
    record.write_text(json.dumps(run))
    reseal(tmp_path)
    before = {p: p.read_bytes() for p in tmp_path.rglob("eval.csv")}
    with pytest.raises(ConfigError, match="damaged or not this trainer's") as refused:
        fit(config(*args, "resume=auto"), tmp_path)
    assert str(refused.value).isprintable()  # one line, no escape codes
    assert {p: p.read_bytes() for p in tmp_path.rglob("eval.csv")} == before


@pytest.mark.slow
@pytest.mark.parametrize("damage", ["flip", "truncate", "empty", "delete"])
def test_damaged_checkpoint_files_are_refused(
    damage, tmp_path, checkpoint_files, config, interrupted
):
    fit, args = interrupted("single", tmp_path / "run")
    for path in checkpoint_files(tmp_path / "run"):
        run_dir = tmp_path / f"{damage}-{path.parent.name}-{path.name}"
        subprocess.run(["cp", "-a", str(tmp_path / "run"), str(run_dir)], check=True)
        target = run_dir / path.relative_to(tmp_path / "run")
        data = bytearray(target.read_bytes())
        if damage == "flip":
            data[len(data) // 2] ^= 0x01
            target.write_bytes(bytes(data))
        elif damage == "truncate":
            target.write_bytes(bytes(data[: len(data) // 2]))
        elif damage == "empty":
            target.write_bytes(b"")
        else:
            target.unlink()
        with pytest.raises(ConfigError, match="damaged or not this trainer's"):
            fit(config(*args, "resume=auto"), run_dir)
        assert not (run_dir / "eval.csv").exists()  # nothing was trained on it, nor written


@pytest.mark.slow
def test_a_deleted_checkpoint_beside_eval_csv_is_refused_under_resume_auto(
    tmp_path, config, eval_rows, interrupted
):
    fit, args = interrupted("single", tmp_path, checkpoints=2)
    assert len(eval_rows(tmp_path)) == 1
    rundir.remove_checkpoint(tmp_path)
    with pytest.raises(ConfigError, match="eval.csv rows but no checkpoint .* delete"):
        fit(config(*args, "resume=auto"), tmp_path)
    (tmp_path / "eval.csv").unlink()  # what the message says: the run then starts over
    fit(config(*args, "resume=auto"), tmp_path)
    assert len(eval_rows(tmp_path)) == 2


@pytest.mark.slow
def test_a_second_process_in_the_run_directory_is_refused(tmp_path, config, fast_overrides):
    lock = rundir.open_run_dir(tmp_path)  # as a running trainer holds it
    try:
        command = [
            sys.executable,
            str(ROOT / "train.py"),
            *fast_overrides,
            f"hydra.run.dir={tmp_path}",
        ]
        result = subprocess.run(command, capture_output=True, text=True)
        assert result.returncode == 2, result.stderr[-2000:]
        assert "error: another process is training in" in result.stderr
        assert "Traceback" not in result.stderr and not (tmp_path / "eval.csv").exists()
    finally:
        os.close(lock)
    train(config(), tmp_path)  # free again once the other process is gone


def _small_files():
    # writes past 1 MiB fail (EFBIG), as on a full disk; the signal would kill the process instead
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (1 << 20, 1 << 20))


@pytest.mark.slow
def test_a_full_disk_exits_4_with_a_failed_file(tmp_path, fast_overrides):
    command = [sys.executable, str(ROOT / "train.py"), *fast_overrides, f"hydra.run.dir={tmp_path}"]
    result = subprocess.run(command, capture_output=True, text=True, preexec_fn=_small_files)
    assert result.returncode == 4, result.stderr[-2000:]
    assert "error: could not write" in result.stderr and "Traceback" not in result.stderr
    assert (tmp_path / "FAILED").read_text().startswith("CheckpointWriteError: could not write")
    assert not (tmp_path / "checkpoint").exists()  # no partial checkpoint is left to resume


# The trainer's CLI on a disk that is full from its first write on: every file opened for
# writing in the run directory is created (a full disk still has inodes), then writes to
# /dev/full, which fails every write with ENOSPC, as a full disk does.
_FULL_DISK = """
import os, sys
run_dir, real_open = sys.argv[1], os.open

def open_on_a_full_disk(path, flags, mode=0o777, *, dir_fd=None):
    fd = real_open(path, flags, mode, dir_fd=dir_fd)
    if flags & os.O_WRONLY and os.fspath(path).startswith(run_dir):
        full = real_open("/dev/full", os.O_WRONLY)
        os.dup2(full, fd)
        os.close(full)
    return fd

os.open = open_on_a_full_disk
from torchrl_dqbs.train.cli import cli

sys.argv = ["train.py", *sys.argv[2:], f"hydra.run.dir={run_dir}"]
cli()
"""


@pytest.mark.slow
def test_a_full_disk_leaves_no_empty_failed_file_and_says_where_in_one_line(
    tmp_path, fast_overrides
):
    run_dir = tmp_path / "run"
    command = [sys.executable, "-c", _FULL_DISK, str(run_dir), *fast_overrides]
    result = subprocess.run(command, capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 4, result.stderr[-2000:]
    assert "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines()[-1] == (
        f"error: No space left on device: {run_dir / 'provenance.json.tmp'}"
    )
    # FAILED is written whole or not at all; no file the trainer began is left behind
    assert sorted(p.name for p in run_dir.iterdir()) == [".hydra", ".lock", "train.log"]


def scalar_steps(run_dir: Path, name: str) -> list[int]:
    lines = (run_dir / "train" / "scalars" / f"{name}.csv").read_text().splitlines()
    return [int(line.split(",")[0]) for line in lines]


def interrupt_at_row(monkeypatch, n: int) -> None:
    """``rundir.append_eval_row`` raises KeyboardInterrupt instead of writing its ``n``-th row."""
    append, rows = rundir.append_eval_row, []

    def append_or_stop(*args, **kwargs):
        rows.append(1)
        if len(rows) == n:
            monkeypatch.setattr(rundir, "append_eval_row", append)
            raise KeyboardInterrupt
        append(*args, **kwargs)

    monkeypatch.setattr(rundir, "append_eval_row", append_or_stop)


@pytest.mark.slow
def test_a_kill_between_a_checkpoint_and_its_rows_loses_no_row(
    tmp_path, monkeypatch, config, eval_rows, returns
):
    """The checkpoint is written first and carries its evaluation's row: resume writes it."""
    args = ["episodes=6", "eval.interval=2"]
    train(config(*args), tmp_path / "whole")
    interrupt_at_row(monkeypatch, 2)  # the second evaluation is checkpointed, its row is not
    with pytest.raises(KeyboardInterrupt):
        train(config(*args), tmp_path / "cut")
    assert len(eval_rows(tmp_path / "cut")) == 1
    train(config(*args, "resume=auto"), tmp_path / "cut")
    assert returns(tmp_path / "cut") == returns(tmp_path / "whole")
    assert scalar_steps(tmp_path / "cut", "eval/return") == scalar_steps(
        tmp_path / "whole", "eval/return"
    )


def tensorboard_steps(run_dir: Path, name: str) -> list[int]:
    """The steps TensorBoard shows for scalar ``name`` (orphaned events purged, as it does)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run_dir / "train"), purge_orphaned_data=True).Reload()
    return [event.step for event in events.Scalars(name)]


@pytest.mark.slow
def test_a_run_checkpoints_at_its_first_evaluation_then_every_interval_and_at_its_end(
    tmp_path, monkeypatch, config, fast_overrides, returns
):
    """A checkpoint is fsynced (tens of milliseconds): a run writes one after its first
    evaluation, then at most every CHECKPOINT_INTERVAL_S, and after its last (which says the run
    is complete), not after every evaluation."""
    monkeypatch.setattr(loop, "CHECKPOINT_INTERVAL_S", 1e9)
    save, episodes = rundir.save_checkpoint, []

    def counted(run_dir, cfg, learner, rb, run):
        episodes.append(run["progress"][0]["episode"])
        return save(run_dir, cfg, learner, rb, run)

    monkeypatch.setattr(rundir, "save_checkpoint", counted)
    args = [*fast_overrides, "episodes=6"]  # evaluations after episodes 2, 4 and 6
    train(config(*args), tmp_path / "run")
    assert episodes == [2, 6] and len(returns(tmp_path / "run")) == 3
    train(config(*args, "resume=true"), tmp_path / "run")  # complete: nothing more to train
    assert episodes == [2, 6] and len(returns(tmp_path / "run")) == 3
    monkeypatch.setattr(loop, "CHECKPOINT_INTERVAL_S", 0.0)
    train(config(*args), tmp_path / "every")
    assert episodes == [2, 6, 2, 4, 6]


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["csv", "tensorboard"])
def test_logger_scalars_are_trimmed_on_resume_like_eval_csv(
    backend, tmp_path, monkeypatch, config, returns
):
    """Lanes checkpoint at most every CHECKPOINT_INTERVAL_S: rows and scalars written after the
    last checkpoint are dropped on resume and written again."""
    steps = scalar_steps if backend == "csv" else tensorboard_steps
    args = ["seed=[1,2]", "episodes=6", "eval.interval=2", f"logger={backend}"]
    train_lanes(config(*args), tmp_path / "whole")
    monkeypatch.setattr(loop, "CHECKPOINT_INTERVAL_S", 1e9)  # the first evaluation's only
    interrupt_at_row(monkeypatch, 4)
    with pytest.raises(KeyboardInterrupt):
        train_lanes(config(*args), tmp_path / "cut")
    written = sum(len(returns(tmp_path / "cut" / f"seed={s}")) for s in (1, 2))
    assert written == 3  # rows after the one checkpoint
    train_lanes(config(*args, "resume=auto"), tmp_path / "cut")
    for seed in (1, 2):
        cut, whole = tmp_path / "cut" / f"seed={seed}", tmp_path / "whole" / f"seed={seed}"
        for name in ("eval/return", "train/epsilon", "train/loss"):
            assert steps(cut, name) == steps(whole, name)
        assert returns(cut) == returns(whole)


def test_each_start_records_its_host_versions_and_mode(tmp_path, config, interrupted):
    fit, args = interrupted("lanes", tmp_path)
    fit(config(*args, "resume=auto"), tmp_path)
    entries = json.loads((tmp_path / "seed=1" / "provenance.json").read_text())
    assert len(entries) == 2 and entries[0]["from_episode"] == 0 < entries[1]["from_episode"]
    assert {e["mode"] for e in entries} == {"lanes"}
    assert entries[0]["torch"] == torch.__version__
    assert entries[0]["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert entries[0]["cpu"] and entries[0]["versions"]["torchrl"]
    # the kernel features, as the kernel lists them (torch's own capability among them)
    flags = next(
        (
            line.split(":", 1)[1].split()
            for line in open("/proc/cpuinfo")
            if line.startswith("flags")
        ),
        [],
    )
    assert entries[0]["cpu_features"] == [f for f in rundir._KERNEL_FEATURES if f in flags]
    if torch.backends.cpu.get_cpu_capability() == "AVX512":
        assert "avx512f" in entries[0]["cpu_features"]


def test_report_facts_are_not_part_of_a_checkpoints_config(config):
    """conf/'s labels, colours and reference returns are for the report: editing them does not
    stop a run from resuming; a training setting does."""
    assert rundir.fingerprint(config("algo.colour=black", "env.best_return=null")) == (
        rundir.fingerprint(config())
    )
    assert rundir.fingerprint(config("lr=1e-4")) != rundir.fingerprint(config())


# -- links, damage, staging, signals ------------------------------------------------------

LINKED = ["eval.csv.tmp", "provenance.json.tmp", "train/scalars/train/loss.csv.tmp", "checkpoint"]


@pytest.mark.parametrize("resume", ["false", "true", "auto"])
@pytest.mark.parametrize("name", LINKED)
def test_a_link_in_the_run_directory_is_refused_and_never_written_through(
    name, resume, tmp_path, config, interrupted
):
    run_dir, target = tmp_path / "run", tmp_path / "target"
    target.write_text("precious")
    if resume != "false":  # a run with a checkpoint to resume
        interrupted("single", run_dir)
        if name == "checkpoint":
            rundir.remove_checkpoint(run_dir)
    (run_dir / name).parent.mkdir(parents=True, exist_ok=True)
    (run_dir / name).symlink_to(target)
    with pytest.raises(ConfigError, match=f"{run_dir / name} is a link") as refused:
        train(config(*SHORT, f"resume={resume}"), run_dir)
    assert "\n" not in str(refused.value)
    assert target.read_text() == "precious"


@pytest.mark.parametrize("resume", ["false", "auto"])
def test_a_lane_directory_that_is_a_link_is_refused(resume, tmp_path, config):
    run_dir, elsewhere = tmp_path / "run", tmp_path / "elsewhere"
    elsewhere.mkdir()
    run_dir.mkdir()
    (run_dir / "seed=2").symlink_to(elsewhere, target_is_directory=True)
    with pytest.raises(ConfigError, match="seed=2 is a link"):
        train_lanes(config("seed=[1,2]", *SHORT, f"resume={resume}"), run_dir)
    assert list(elsewhere.iterdir()) == []


@pytest.mark.parametrize("mode", ["run", "sweep"])
@pytest.mark.parametrize("name", [".hydra/config.yaml", ".hydra/overrides.yaml", "train.log"])
@pytest.mark.slow
def test_a_link_where_hydra_writes_is_refused_before_hydra_writes(
    mode, name, tmp_path, fast_overrides
):
    """Hydra writes .hydra/ and train.log before the trainer starts: its callback refuses the
    link first, so nothing is created outside (a dangling link: Hydra would create its target)."""
    target = tmp_path / "target"
    if mode == "run":
        run_dir = tmp_path / "run"
        where = [f"hydra.run.dir={run_dir}"]
    else:
        run_dir = tmp_path / "sweep" / "job"
        where = ["-m", f"hydra.sweep.dir={tmp_path / 'sweep'}", "hydra.sweep.subdir=job"]
    command = [sys.executable, str(ROOT / "train.py"), *where, *fast_overrides]
    (run_dir / name).parent.mkdir(parents=True, exist_ok=True)
    (run_dir / name).symlink_to(target)
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 2, result.stderr[-2000:]
    assert result.stderr.strip().splitlines() == [
        f"error: {run_dir / name} is a link (to {target}): the trainer writes only inside its "
        "run directory and never through links; remove it (nothing was written)."
    ]
    assert not target.exists()
    assert [p for p in run_dir.rglob("*") if not p.is_dir()] == [run_dir / name]


@pytest.mark.slow
def test_a_failed_file_that_is_a_link_is_not_written_through(tmp_path, fast_overrides):
    """A sweep writes FAILED for a refused job: never through a link planted there."""
    job, target = tmp_path / "sweep" / "job", tmp_path / "target"
    job.mkdir(parents=True)
    target.write_text("precious")
    (job / "FAILED").symlink_to(target)  # refused: the sweep then writes FAILED, not through it
    command = [sys.executable, str(ROOT / "train.py"), "-m", *fast_overrides]
    command += [f"hydra.sweep.dir={tmp_path / 'sweep'}", "hydra.sweep.subdir=job"]
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr[-2000:]
    assert result.stderr.strip().splitlines()[-1] == (
        f"error: {job / 'FAILED'} is a link (to {target}): the trainer writes only inside "
        "its run directory and never through links; remove it (nothing was written)."
    )
    assert target.read_text() == "precious"


DAMAGES = {
    "truncated mid-row": lambda b: b[: b.rindex(b",")],
    "emptied": lambda b: b"",
    "headerless": lambda b: b[b.index(b"\n") + 1 :],
    "torn last row": lambda b: b + b"4,61,1.5",
    "binary garbage": lambda b: bytes(range(256)) * 3,
}


@pytest.mark.slow
@pytest.mark.parametrize("damage", list(DAMAGES))
def test_a_damaged_eval_csv_is_rebuilt_from_the_checkpoint(
    damage, tmp_path, config, eval_rows, interrupted, returns
):
    """Each checkpoint carries its run's rows: eval.csv is rebuilt from them on resume, to the
    bytes the undamaged run resumes to."""
    fit, args = interrupted("single", tmp_path / "clean", checkpoints=2)
    assert len(eval_rows(tmp_path / "clean")) == 1  # the second row is the checkpoint's only
    shutil.copytree(tmp_path / "clean", tmp_path / "damaged")
    csv_path = tmp_path / "damaged" / "eval.csv"
    csv_path.write_bytes(DAMAGES[damage](csv_path.read_bytes()))
    for run in ("clean", "damaged"):
        fit(config(*args, "resume=true"), tmp_path / run)
    fit(config(*args), tmp_path / "whole")
    assert csv_path.read_bytes() == (tmp_path / "clean" / "eval.csv").read_bytes()
    assert returns(tmp_path / "damaged") == returns(tmp_path / "whole")
    assert len(returns(tmp_path / "whole")) == 2


@pytest.mark.slow
@pytest.mark.parametrize("damage", [None, "emptied", "torn last row"])
def test_an_earlier_trainers_checkpoint_without_rows_resumes_on_its_eval_csv(
    damage, tmp_path, config, interrupted, reseal, returns
):
    """A run record written before records carried their rows: eval.csv's rows up to the
    checkpoint are kept and its pending one written; a damaged eval.csv is refused instead."""
    fit, args = interrupted("single", tmp_path / "cut", checkpoints=2)
    (record,) = (tmp_path / "cut" / "checkpoint" / "components").glob("*-run/value.json")
    run = json.loads(record.read_text())
    del run["rows"]
    record.write_text(json.dumps(run))
    reseal(tmp_path / "cut")
    csv_path = tmp_path / "cut" / "eval.csv"
    if damage is not None:
        csv_path.write_bytes(DAMAGES[damage](csv_path.read_bytes()))
        with pytest.raises(ConfigError, match="damaged or not this trainer's") as refused:
            fit(config(*args, "resume=true"), tmp_path / "cut")
        assert "\n" not in str(refused.value)
        return
    fit(config(*args, "resume=true"), tmp_path / "cut")
    fit(config(*args), tmp_path / "whole")
    assert returns(tmp_path / "cut") == returns(tmp_path / "whole")
    assert len(returns(tmp_path / "whole")) == 2


@pytest.mark.parametrize("resume", ["false", "auto"])
def test_a_damaged_eval_csv_without_a_checkpoint_is_refused_not_overwritten(
    resume, tmp_path, config
):
    (tmp_path / "eval.csv").write_bytes(bytes(range(256)) * 3)
    with pytest.raises(ConfigError, match="already holds a run|rows but no checkpoint"):
        train(config(*SHORT, f"resume={resume}"), tmp_path)
    assert (tmp_path / "eval.csv").read_bytes() == bytes(range(256)) * 3


def test_a_damaged_scalars_csv_is_refused_in_one_line(tmp_path, config, interrupted):
    fit, args = interrupted("single", tmp_path, checkpoints=2)
    (tmp_path / "train" / "scalars" / "train" / "loss.csv").write_bytes(bytes(range(256)))
    with pytest.raises(ConfigError, match=r"loss.csv is damaged \(not lines of step,value\)"):
        fit(config(*args, "resume=true"), tmp_path)


@pytest.mark.slow
def test_staging_directories_a_killed_checkpoint_write_left_are_removed(
    tmp_path, config, interrupted, returns
):
    fit, args = interrupted("single", tmp_path / "cut")
    left = [
        tmp_path / "cut" / name for name in (f".checkpoint.tmp.stage-{'a1' * 16}", "checkpoint.tmp")
    ]
    for path in left:  # as a kill inside torchrl.checkpoint's save leaves them
        (path / "components").mkdir(parents=True)
        (path / "components" / "state.pt").write_bytes(b"\0" * 1000)
    other = tmp_path / "cut" / ".checkpoint.tmp.stage-notours"  # not a name the trainer makes
    other.mkdir()
    fit(config(*args, "resume=true"), tmp_path / "cut")
    fit(config(*args), tmp_path / "whole")
    assert not any(path.exists() for path in left) and other.is_dir()
    assert returns(tmp_path / "cut") == returns(tmp_path / "whole")


@pytest.mark.slow
@pytest.mark.parametrize(
    "signum, seeds, code", [(signal.SIGTERM, "7", 143), (signal.SIGINT, "[1,2]", 130)]
)
def test_a_signal_checkpoints_at_the_batch_end_and_the_resumed_run_loses_nothing(
    signum, seeds, code, tmp_path, config, eval_rows, fast_overrides, returns
):
    """SIGTERM (a preemption) or SIGINT (Ctrl-C) after the first evaluation row: the run
    checkpoints, exits 128 + the signal, and resume=auto continues it to the uninterrupted run."""
    args = [*fast_overrides, f"seed={seeds}", "episodes=30", "eval.interval=2"]
    run_dir = tmp_path / "stopped"
    first = run_dir / ("eval.csv" if seeds == "7" else "seed=1/eval.csv")
    command = [sys.executable, str(ROOT / "train.py"), *args, f"hydra.run.dir={run_dir}"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    with open(tmp_path / "stderr", "w") as log:
        process = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=log)
        while process.poll() is None and not (first.exists() and len(eval_rows(first.parent))):
            time.sleep(0.01)
        process.send_signal(signum)
        process.wait()
    stderr = (tmp_path / "stderr").read_text()
    assert process.returncode == code, stderr[-2000:]
    assert stderr.strip().splitlines()[-1] == (
        f"stopped: {signal.Signals(signum).name}: checkpointed at the end of the batch; "
        "resume=auto continues the run"
    )
    assert 0 < len(eval_rows(first.parent)) < 15  # it stopped mid-run, its rows written
    previous = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    fit = train if seeds == "7" else train_lanes
    fit(config(*args, "resume=auto"), run_dir)
    fit(config(*args), tmp_path / "whole")
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == previous
    for lane in [""] if seeds == "7" else ["seed=1", "seed=2"]:
        assert returns(run_dir / lane) == returns(tmp_path / "whole" / lane)
        assert len(returns(run_dir / lane)) == 15
