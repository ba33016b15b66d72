"""The config schema (torchrl_dqbs/train/schema.py): types while Hydra composes, check() after.

Through ``python train.py`` where what the user sees matters (one line on stderr, exit code 2,
no traceback, nothing trained); check() directly otherwise.
"""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import OmegaConf

from torchrl_dqbs.train.loop import train
from torchrl_dqbs.train.schema import SEEDS, ConfigError, check

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}
ENV.pop("HYDRA_FULL_ERROR", None)


@pytest.fixture
def run(tmp_path, fast_overrides):
    """``run(*overrides, env=ENV)``: train.py with the fast overrides and these, run in
    tmp_path (its run directory tmp_path/run)."""

    def train_py(*overrides: str, env=ENV) -> subprocess.CompletedProcess:
        command = [sys.executable, str(ROOT / "train.py"), f"hydra.run.dir={tmp_path / 'run'}"]
        return subprocess.run(
            [*command, *fast_overrides, *overrides],
            capture_output=True,
            text=True,
            env=env,
            cwd=tmp_path,
        )

    return train_py


@pytest.mark.slow
@pytest.mark.parametrize(
    "override, line",
    [
        # refused by the schema's types while Hydra composes
        ("lr=fast", "error: lr='fast' is invalid: it must be a finite number > 0."),
        ("compile=maybe", "error: compile='maybe' is invalid: it must be true or false."),
        ("fused=true", "error: fused is no longer a config key: the trainer has one gradient"),
        ("lanes=exact", "error: lanes is no longer a config key: a list of seeds always trains"),
        ("network.num_cells=abc", "error: network.num_cells='abc' is invalid: it must be a non-"),
        ("env=nope", "error: In 'config': Could not find 'env/nope' Available options in 'env':"),
        ("eval.intervall=3", "error: eval.intervall is not a config key (did you mean eval.int"),
        # added by Hydra (`+key` forces a key in), refused by check()
        ("+foo=1", "error: foo is not a config key: conf/config.yaml lists the keys."),
        # refused by check()'s ranges and rules
        ("seed=-5", "error: seed=-5 is invalid: an int, or a list of distinct ints"),
        ("seed=1e20", "error: seed=1e+20 is invalid: an int, or a list of distinct ints"),
        ("network.num_cells=[0]", "error: network.num_cells=[0] is invalid: it must be a non-"),
        ("batch_size=100001", "error: batch_size=100001 is invalid: it must be <= buffer.size"),
        (
            "algo.loss._target_=builtins.dict",
            "error: algo.loss._target_='builtins.dict' is invalid: the import path of a "
            "LossModule class (e.g. torchrl.objectives.DQNLoss).",
        ),
        (
            "algo.backward_loss._target_=torchrl.objectives.HardUpdate",
            "error: algo.backward_loss._target_='torchrl.objectives.HardUpdate' is invalid: the "
            "import path of a LossModule class",
        ),
        (
            "buffer.sampler._target_=builtins.dict",
            "error: buffer.sampler._target_='builtins.dict' is invalid: the import path of a "
            "Sampler class",
        ),
        (
            "network._target_=torchrl.objectives.HardUpdate",
            "error: network._target_='torchrl.objectives.HardUpdate' is invalid: the import path of "
            "a network class",
        ),
    ],
)
def test_a_mistake_is_one_line_and_exit_2(override, line, tmp_path, run):
    result = run(override)
    assert result.returncode == 2, result.stderr[-2000:]
    assert "Traceback" not in result.stderr
    assert result.stderr.strip().count("\n") == 0, result.stderr
    assert result.stderr.startswith(line), result.stderr
    assert not (tmp_path / "run" / "eval.csv").exists()


@pytest.mark.slow
def test_hydra_full_error_still_shows_the_traceback(tmp_path, run):
    result = run("lr=fast", env={**ENV, "HYDRA_FULL_ERROR": "1"})
    assert result.returncode != 0 and "Traceback" in result.stderr


@pytest.mark.slow
def test_integer_valued_floats_are_ints_and_train(tmp_path, config, run):
    """They passed validation and crashed later; now the run trains on their ints."""
    cfg = check(config("backward_steps=3.0", "batch_size=12.0", "frames_per_batch=2.0"))
    for key, value in [("backward_steps", 3), ("batch_size", 12), ("frames_per_batch", 2)]:
        assert type(cfg[key]) is int and cfg[key] == value
    result = run("backward_steps=3.0", "batch_size=12.0", "frames_per_batch=2.0")
    assert result.returncode == 0, result.stderr[-2000:]
    assert (tmp_path / "run" / "eval.csv").exists()


def test_integer_valued_floats_anywhere_and_in_interpolations(config):
    cfg = check(config("env.episodes=4.0", "episodes=${env.episodes}", "seed=[1.0,2]"))
    assert type(cfg.episodes) is int and cfg.episodes == 4
    assert list(cfg.seed) == [1, 2] and all(type(s) is int for s in cfg.seed)
    cfg = check(config("frames=1e3", "target_update_interval=5.0"))
    assert (cfg.frames, cfg.target_update_interval) == (1000, 5)


@pytest.mark.parametrize(
    "override", ["backward_steps=3.5", "batch_size=12.5", "frames_per_batch=2.5", "frames=1e400"]
)
def test_other_floats_are_refused_where_an_integer_is_due(override, config):
    key = override.split("=")[0]
    with pytest.raises(ConfigError, match=rf"^{key}=\S+ is invalid: .*an integer >= 1"):
        check(config(override))


@pytest.mark.parametrize(
    "overrides, key",
    [
        (["buffer=prioritized", "buffer.alpha=inf"], "buffer.alpha"),
        (["buffer=prioritized", "buffer.alpha=nan"], "buffer.alpha"),
        (["buffer=prioritized", "buffer.beta=inf"], "buffer.beta"),
        (["buffer=prioritized", "buffer.eps=inf"], "buffer.eps"),
        (["buffer=paper_prioritized", "buffer.alpha=0"], "buffer.alpha"),
        (["lr=inf"], "lr"),
        (["lr=nan"], "lr"),
        (["gamma=nan"], "gamma"),
        (["gamma=-0.5"], "gamma"),
        (["eval.gamma=0"], "eval.gamma"),
        (["exploration.eps_init=nan"], "exploration.eps_init"),
        (["exploration.eps_end=-0.1"], "exploration.eps_end"),
        (["exploration.eps_decay=1.01"], "exploration.eps_decay"),
        (["eval.seed_offset=-1"], "eval.seed_offset"),
    ],
)
def test_every_float_range_refuses_its_outsiders(overrides, key, config):
    with pytest.raises(ConfigError, match=rf"^{key}=\S+ is invalid"):
        check(config(*overrides))


def test_float_ranges_take_their_bounds(config):
    cfg = check(config("gamma=1", "exploration.eps_end=0", "exploration.eps_init=1", "lr=1e-9"))
    assert (cfg.gamma, cfg.exploration.eps_end, cfg.exploration.eps_init) == (1, 0, 1)


def test_priorities_are_the_prioritized_buffers_only(config):
    with pytest.raises(ConfigError, match=r"^buffer.alpha=0.3 is invalid with buffer=random"):
        check(config("buffer.alpha=0.3"))
    with pytest.raises(ConfigError, match=r"^buffer.beta=null is invalid: it must be a number"):
        check(config("buffer=prioritized", "buffer.beta=null"))


@pytest.mark.parametrize("cells", ["[0]", "[-4]", "[]", "[64,0]", "[[64]]", "[64,[32]]"])
def test_num_cells_is_a_non_empty_list_of_positive_ints(cells, config):
    with pytest.raises(ConfigError, match=r"^network.num_cells=.* non-empty list of integers >= 1"):
        check(config(f"network.num_cells={cells}"))
    assert list(check(config("network.num_cells=[1]")).network.num_cells) == [1]


@pytest.mark.parametrize("seed", ["-5", "1e20", str(SEEDS), "true", "[1,-5]", "[1,1]", "[]"])
def test_seeds_out_of_range_are_refused(seed, config):
    with pytest.raises(ConfigError, match=r"^seed=.* is invalid: an int, or a list of distinct"):
        check(config(f"seed={seed}"))


def test_the_largest_seed_trains_its_episodes_and_evaluations(tmp_path, config):
    """seed + eval.seed_offset + an episode's index is what gymnasium's reset(seed=) gets."""
    progress = train(config(f"seed={SEEDS - 1}"), tmp_path)
    assert progress.episode == 4


def test_batch_size_fits_the_buffer(config):
    with pytest.raises(ConfigError, match=r"^batch_size=101 is invalid: it must be <= buffer"):
        check(config("buffer.size=100", "batch_size=101"))
    assert check(config("buffer.size=100", "batch_size=100")).batch_size == 100


def test_unknown_keys_are_refused_and_group_keys_kept(config):
    with pytest.raises(ConfigError, match=r"^exploration.eps_int is not a config key \(did you"):
        check(config("+exploration.eps_int=0.5"))
    cfg = check(config("+env.label=CartPole", "+buffer._target_=x.Y", "+algo.note=red"))
    assert (cfg.env.label, cfg.buffer._target_, cfg.algo.note) == ("CartPole", "x.Y", "red")


@pytest.mark.parametrize(
    "override, near",
    [
        ("buffer.sizee=5", "buffer.size"),
        ("+algo.stepss=2", "algo.steps"),
        ("env.episode=3", "env.episodes"),
    ],
)
def test_a_misspelt_key_of_an_open_group_is_refused_with_its_near_match(override, near, config):
    """The groups are open to their own keys (above), not to a declared key misspelt."""
    key = override.lstrip("+").split("=")[0]
    with pytest.raises(ConfigError, match=rf"^{key} is not a key of .* \(did you mean {near}\?\)"):
        check(config(override))


def test_a_broken_interpolation_is_one_line(config):
    with pytest.raises(ConfigError, match=r"^\S+ cannot be resolved: Interpolation key 'paper_"):
        check(config("env=lunarlander", "+preset=paper_best"))


def test_the_schema_adds_the_eval_seed_offset(config):
    assert check(config()).eval.seed_offset == 1_000_000


def _sweep_points(experiment: str) -> list[list[str]]:
    """The overrides of each job of ``+experiment=...``'s sweep, as Hydra's sweeper reads them."""
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        base = compose("config", overrides=[f"+experiment={experiment}"], return_hydra_config=True)
    params = OmegaConf.to_container(base.hydra.sweeper.params)
    overrides = OverridesParser.create().parse_overrides([f"{k}={v}" for k, v in params.items()])
    return [
        list(point)
        for point in itertools.product(
            *(
                [f"{o.get_key_element()}={v}" for v in o.sweep_string_iterator()]
                if o.is_sweep_override()
                else [o.input_line]
                for o in overrides
            )
        )
    ]


@pytest.mark.slow
@pytest.mark.parametrize(
    "experiment", sorted(p.stem for p in (ROOT / "conf" / "experiment").glob("*.yaml"))
)
def test_every_job_of_every_experiment_passes_check(experiment):
    points = _sweep_points(experiment)
    assert points
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        for point in points:
            check(compose("config", overrides=[f"+experiment={experiment}", *point]))


@pytest.mark.parametrize(
    "overrides",
    [
        ["+preset=paper_best", f"env={env}", f"buffer={buffer}"]
        for env in ("cartpole", "acrobot", "mountaincar")
        for buffer in ("random", "prioritized")
    ]
    + [["+preset=torchrl_recipe", "env=cartpole_v1", f"algo={algo}"] for algo in ("dqn", "dqbs")],
)
def test_every_preset_passes_check(overrides):
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        check(compose("config", overrides=overrides))


def test_a_buffer_is_prioritized_by_its_samplers_class(config):
    """conf/buffer/*.yaml choose the sampler by _target_: priorities follow its class, and a
    name that is not a sampler class is refused with one line."""
    assert check(config("buffer=prioritized")).buffer.alpha == 0.5
    with pytest.raises(ConfigError, match=r"^buffer.alpha=0.5 is invalid with buffer=prioritized"):
        check(config("buffer=prioritized", "buffer.sampler._target_=torchrl_dqbs.BackwardSampler"))
    with pytest.raises(ConfigError, match=r"^buffer.sampler._target_='nope.Sampler' is invalid"):
        check(config("buffer.sampler._target_=nope.Sampler"))


@pytest.mark.parametrize("experiment", ["comparison_16_seeds", "torchrl_recipe", "lunarlander"])
def test_replication_seeds_are_fresh_and_share_no_episode_seed(experiment, config):
    """``+experiment=[X,replication]`` keeps X's grid and swaps in 16 new seeds: none of X's,
    and no episode seed (seed + i, i < 1000) nor evaluation seed shared with X's runs."""

    def seeds(points):
        (value,) = {o.split("=", 1)[1] for p in points for o in p if o.startswith("seed=")}
        return [int(s) for s in value.strip("[]").split(",")]

    original = _sweep_points(experiment)
    replication = _sweep_points(f"[{experiment},replication]")

    def grid(points):
        return [[o for o in p if not o.startswith("seed=")] for p in points]

    assert grid(replication) == grid(original)
    old, new = seeds(original), seeds(replication)
    assert len(new) == 16 == len(set(new))
    episodes = {s + i for s in old for i in range(1000)}
    assert not episodes & {s + i for s in new for i in range(1000)}
    offset = check(config()).eval.seed_offset
    assert not {s + offset + i for s in old + new for i in range(1000)} & (
        episodes | {s + i for s in new for i in range(1000)}
    )
