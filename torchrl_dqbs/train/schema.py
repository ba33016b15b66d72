"""The trainer's config schema: what each key of ``conf/`` may hold, checked before any work.

Two layers, one declaration (:class:`Config`):

- types, as Hydra structured configs: :class:`Config` is registered in Hydra's ConfigStore as
  ``schema`` and heads the defaults list of ``conf/config.yaml``, so Hydra refuses a value of the
  wrong type (``lr=fast``, ``network.num_cells=abc``) while it composes;
- :func:`check`: what types cannot say. Each field's range or choices (its ``metadata``), the
  rules between keys, those of lanes (``seed=[...]``), integer-valued floats made ints
  (``backward_steps=3.0``), and keys that ``+key=...`` added (Hydra adds them even to a typed
  config) refused.

Every refusal is a :class:`ConfigError` of one line naming the key and what it allows.

Application module: imports the library, gymnasium, torch and Hydra; the library never imports it.
"""

import difflib
import importlib
import math
import re
import typing
from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any, List, Optional, Union

import gymnasium as gym
import torch
from hydra.core.config_store import ConfigStore
from hydra.errors import HydraException
from omegaconf import MISSING, DictConfig, ListConfig, OmegaConf
from omegaconf.errors import (
    ConfigAttributeError,
    ConfigKeyError,
    InterpolationResolutionError,
    MissingMandatoryValue,
    OmegaConfBaseException,
)
from torch import nn
from torchrl.data import PrioritizedSampler
from torchrl.data.replay_buffers import Sampler
from torchrl.envs.transforms import Transform
from torchrl.objectives import LossModule


class ConfigError(ValueError):
    """A user's configuration mistake: reported as one line, before any work."""


LOGGERS = ("csv", "tensorboard", "wandb")
# Keys of earlier trainers, each refused with what replaced it.
REMOVED_KEYS = {
    "fused": "the trainer has one gradient step, the loss modules' (compile=true compiles it)",
    "lanes": "a list of seeds always trains as batched lanes, in distribution; the committed "
    "results' exact lanes rerun at the commits results/README.md names (docs/training.md)",
}
SEEDS = 2**32  # seeds are in [0, SEEDS): derived seeds (seed + eval.seed_offset + episode) are
# non-negative ints, which gymnasium's reset(seed=) takes at any size, far below torch's 2**64
SEED_RULE = "an int, or a list of distinct ints (one lane each), in [0, 2**32)"

# OmegaConf refuses 3.0 for an int field: a count is typed a number, and check() makes an
# integer-valued one an int (3.0 -> 3) and refuses the others (3.5).
Count = Union[int, float]
TriState = Union[bool, str]  # true, false or 'auto' (check() refuses other strings)
TRI_STATE = (True, False, "auto")


@dataclass(frozen=True)
class Range:
    """The numbers a key allows: ``Range(0, 1, low_open=True)`` is (0, 1], ``Range(1)`` >= 1."""

    low: float
    high: float | None = None
    low_open: bool = False

    def __contains__(self, x: float) -> bool:
        above = x > self.low if self.low_open else x >= self.low
        return above and (self.high is None or x <= self.high)

    def __str__(self) -> str:
        if self.high is None:
            return f"{'>' if self.low_open else '>='} {self.low:g}"
        return f"in {'(' if self.low_open else '['}{self.low:g}, {self.high:g}]"


AT_LEAST_1 = Range(1)
POSITIVE = Range(0, low_open=True)
NON_NEGATIVE = Range(0)
DISCOUNT = Range(0, 1, low_open=True)
PROBABILITY = Range(0, 1)


def key(range: Range | None = None, choices: tuple = (), note: str = "", default: Any = MISSING):
    """A schema field: its ``range`` or ``choices``, and a ``note`` for the error message."""
    return field(default=default, metadata={"range": range, "choices": choices, "note": note})


# The groups are open: conf/<group>/*.yaml may hold keys besides these (facts the report reads,
# a ``_target_``'s arguments); check() types the ones declared here.
OPEN_GROUPS = ("env", "algo", "buffer", "network")


@dataclass
class EnvConfig:
    name: str = MISSING
    id: str = MISSING  # a registered gymnasium env (check() asks gymnasium)
    episodes: Count = key(AT_LEAST_1)
    make: Any = MISSING  # a _target_ node: the env of each seed (gymnasium.make(id) in conf/)


@dataclass
class AlgoConfig:
    name: str = MISSING  # a file of conf/algo/: a new algorithm is a new file
    steps: Count = key(AT_LEAST_1, note="gradient steps per iteration")
    chain: bool = MISSING  # one chain of `steps` steps, or a fresh batch for each step
    # _target_ nodes of LossModule classes: step 0's, and steps 1..'s (null: step 0's module)
    loss: Any = MISSING
    backward_loss: Any = None
    sampler: Any = None  # a _target_ node of a Sampler; null: the buffer's
    transform: Any = None  # a _target_ node of a replay-buffer Transform, applied on write


@dataclass
class BufferConfig:
    name: str = MISSING  # a file of conf/buffer/: a new buffer is a new file
    size: Count = key(AT_LEAST_1)
    # a prioritized buffer's (null where it has no priorities): all three or none
    alpha: Optional[float] = key(NON_NEGATIVE, default=None, note="the priority exponent")
    beta: Optional[float] = key(NON_NEGATIVE, default=None, note="the annealing rate")
    eps: Optional[float] = key(POSITIVE, default=None, note="added to |delta|")
    # the losses' reduction: "sum" for the paper code's buffer, whose weights carry its 1 / n
    loss_reduction: str = key(choices=("mean", "sum"), default="mean")
    # _target_ nodes, instantiated by the build with backward_steps (the writer with the sampler)
    sampler: Any = MISSING
    writer: Any = None


@dataclass
class LoggerConfig:
    backend: str = key(choices=LOGGERS)
    project: Optional[str] = None  # wandb's


@dataclass
class NetworkConfig:
    _target_: str = MISSING  # built with in_features and out_features (train/build.py)
    num_cells: List[int] = key(AT_LEAST_1, note="the hidden layers' widths, at least one")


@dataclass
class ExplorationConfig:
    eps_init: float = key(PROBABILITY)
    eps_decay: float = key(DISCOUNT)
    eps_end: float = key(PROBABILITY)
    annealing_frames: Optional[Count] = key(AT_LEAST_1, note="null: epsilon decays per episode")


@dataclass
class EvalConfig:
    interval: Count = key(AT_LEAST_1)
    episodes: Count = key(AT_LEAST_1)
    gamma: float = key(DISCOUNT)
    # evaluation episode i of seed s starts from seed s + seed_offset + i
    seed_offset: Count = key(NON_NEGATIVE, default=1_000_000)


@dataclass
class Config:
    """conf/config.yaml's keys and what each may hold; conf/ holds the values."""

    env: EnvConfig = field(default_factory=EnvConfig)
    algo: AlgoConfig = field(default_factory=AlgoConfig)
    buffer: BufferConfig = field(default_factory=BufferConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    # typed Any: OmegaConf has no Union with a list
    seed: Any = key(note=SEED_RULE)
    backward_steps: Count = key(AT_LEAST_1, note="1 is DQN")
    batch_size: Count = key(AT_LEAST_1)
    lr: float = key(POSITIVE)
    frames_per_batch: Count = key(AT_LEAST_1, note="1: the paper's")
    updates_per_batch: Count = key(AT_LEAST_1)
    replay_start_frames: Optional[Count] = key(
        AT_LEAST_1, note="null: iterations start once the buffer holds batch_size transitions"
    )
    target_update_interval: Optional[Count] = key(
        AT_LEAST_1, note="null: a target copy at every episode end"
    )
    gamma: float = key(DISCOUNT)
    episodes: Count = key(AT_LEAST_1)
    frames: Optional[Count] = key(AT_LEAST_1, note="null: a run is `episodes` long")
    device: str = MISSING  # cpu or cuda[:N]
    resume: TriState = key(choices=TRI_STATE)
    compile: bool = MISSING
    network: NetworkConfig = field(default_factory=NetworkConfig)
    exploration: ExplorationConfig = field(default_factory=ExplorationConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    progress: bool = MISSING
    paper_best: Any = None  # +preset=paper_best's table, which its interpolations read


def schema() -> DictConfig:
    """:class:`Config` as OmegaConf holds it, its :data:`OPEN_GROUPS` open to more keys."""
    node = OmegaConf.structured(Config)
    for group in OPEN_GROUPS:
        OmegaConf.set_struct(node[group], False)
    return node


ConfigStore.instance().store(name="schema", node=schema())


# -- check -------------------------------------------------------------------


def check(cfg: DictConfig) -> DictConfig:
    """``cfg`` merged into the schema, resolved, its integer-valued floats made ints, and
    checked; raises :class:`ConfigError` naming the first invalid key and what is allowed."""
    try:
        # as a plain tree: a typed cfg (Hydra's) brings along the keys `+key=` forced into it
        checked = OmegaConf.merge(schema(), OmegaConf.to_container(cfg))
        _check_fields(checked, Config, "")  # reads each key: an interpolation fails with its key
        _check_open_groups(checked)
        OmegaConf.resolve(checked)  # what the fields do not hold: the groups' other keys
    except OmegaConfBaseException as err:
        raise config_error(err) from None
    _check_rules(checked)
    return checked


def config_error(err: HydraException | OmegaConfBaseException) -> ConfigError:
    """Hydra's or OmegaConf's refusal of a key, a value or an override, as one line."""
    if isinstance(err, HydraException):  # while composing: OmegaConf's refusal is its cause
        cause = err.__cause__
        if isinstance(cause, OmegaConfBaseException) and cause.full_key:
            return config_error(cause)
        # e.g. env=nope: Hydra's lines list the options, then its search path
        return ConfigError(" ".join(str(err).split("Config search path:")[0].split()))
    key = err.full_key or ""
    first = str(err).splitlines()[0]  # OmegaConf's own message, without its full_key lines
    if isinstance(err, InterpolationResolutionError):
        return ConfigError(f"{key} cannot be resolved: {first}.")
    if isinstance(err, (ConfigKeyError, ConfigAttributeError)):  # a key the schema lacks
        parent, _, name = key.rpartition(".")
        if not parent and name in REMOVED_KEYS:
            return ConfigError(f"{name} is no longer a config key: {REMOVED_KEYS[name]}.")
        siblings = OmegaConf.select(schema(), parent) if parent else schema()
        keys = list(siblings) if isinstance(siblings, DictConfig) else []  # hydra.*: Hydra's
        near = difflib.get_close_matches(name, keys, n=1)
        hint = f" (did you mean {parent + '.' if parent else ''}{near[0]}?)" if near else ""
        return ConfigError(f"{key} is not a config key{hint}: conf/config.yaml lists the keys.")
    hint, meta = _declaration(re.sub(r"\[\d+\]$", "", key))
    if hint is None:  # a key of a group's own (conf/env/*.yaml ...), which the schema leaves be
        return ConfigError(f"{key}: {first}.")
    if isinstance(err, MissingMandatoryValue):
        return ConfigError(f"{key} is missing: it must be {_allowed(hint, meta)}.")
    return ConfigError(f"{key}={_show(err.value)} is invalid: it must be {_allowed(hint, meta)}.")


def _show(value: Any) -> str:
    """A value as the user writes it on the command line."""
    if isinstance(value, bool):
        return str(value).lower()
    if value is None:
        return "null"
    if isinstance(value, float) and value.is_integer() and abs(value) < 2**53:
        return str(int(value))  # lr=-1 arrives as -1.0
    if isinstance(value, (ListConfig, DictConfig)):
        return repr(OmegaConf.to_container(value))
    return repr(value)


def _declaration(key: str) -> tuple[Any, dict]:
    """The type hint and metadata :class:`Config` declares for a dotted ``key``."""
    cls, hint, meta = Config, None, {}
    for name in key.split("."):
        declared = {f.name: f for f in fields(cls)} if is_dataclass(cls) else {}
        if name not in declared:
            return None, {}
        hint, meta = typing.get_type_hints(cls)[name], dict(declared[name].metadata)
        cls = hint
    return hint, meta


def _is_count(hint: Any) -> bool:
    return {int, float} <= set(typing.get_args(hint))


def _allowed(hint: Any, meta: dict) -> str:
    """What a field allows, in words: ``an integer >= 1``, ``null or a number > 0``."""
    args = typing.get_args(hint)
    if meta.get("choices"):
        *rest, last = (_show(c) if not isinstance(c, str) else c for c in meta["choices"])
        words = f"{', '.join(rest)} or {last}"
    elif hint is Any:
        return meta["note"]
    elif typing.get_origin(hint) is list:  # of ints: network.num_cells
        words = "a non-empty list of integers"
    elif _is_count(hint):
        words = "an integer"
    elif float in (hint, *args):
        words = "a finite number"
    elif bool in (hint, *args):
        words = "true or false"
    else:
        words = "a string"
    if meta.get("range") is not None:
        words += f" {meta['range']}"
    if type(None) in args:
        words = f"null or {words}"
    return words + (f" ({meta['note']})" if meta.get("note") else "")


def _check_fields(node: DictConfig, cls: type, prefix: str) -> None:
    """Each field of ``node`` against its declaration in ``cls``, ints made of counts."""
    hints = typing.get_type_hints(cls)
    # the keys before the groups: a group's key may interpolate one (algo.steps: ${backward_steps})
    for f in sorted(fields(cls), key=lambda f: is_dataclass(hints[f.name])):
        name, hint, meta = f.name, hints[f.name], dict(f.metadata)
        if is_dataclass(hint):
            _check_fields(node[name], hint, f"{prefix}{name}.")
            continue
        value = node[name]
        if value is None or hint is Any:
            continue  # None where Optional allows it (OmegaConf refused it elsewhere)
        fail = ConfigError(
            f"{prefix}{name}={_show(value)} is invalid: it must be {_allowed(hint, meta)}."
        )
        if typing.get_origin(hint) is list:
            if not value:
                raise fail
            for i, item in enumerate(value):
                if not isinstance(item, float | int):  # e.g. a list in the list of numbers
                    raise fail
                value[i] = _number(item, typing.get_args(hint)[0], meta, fail)
        else:
            node[name] = _number(value, hint, meta, fail)


def _check_open_groups(cfg: DictConfig) -> None:
    """A group's own keys may be any but a misspelt declared one (``buffer.sizee``)."""
    for group in OPEN_GROUPS:
        declared = [f.name for f in fields(typing.get_type_hints(Config)[group])]
        for name in set(cfg[group]) - set(declared):
            near = difflib.get_close_matches(name, declared, n=1, cutoff=0.8)
            if near:
                raise ConfigError(
                    f"{group}.{name} is not a key of {group} (did you mean {group}.{near[0]}?): "
                    "the schema (torchrl_dqbs/train/schema.py) lists the keys."
                )


def _number(value: Any, hint: Any, meta: dict, fail: ConfigError) -> Any:
    """``value`` checked against its range or choices; an integer-valued float of a count an int."""
    if meta.get("choices") and value not in meta["choices"]:
        raise fail
    if not isinstance(value, float | int) or isinstance(value, bool):
        return value
    if not math.isfinite(value) or (_is_count(hint) and not float(value).is_integer()):
        raise fail
    if _is_count(hint):
        value = int(value)
    if meta.get("range") is not None and value not in meta["range"]:
        raise fail
    return value


def _check_rules(cfg: DictConfig) -> None:
    """The seeds, and the rules between keys."""

    def need(ok: bool, key: str, why: str, shown: str | None = None) -> None:
        """Refuses ``key``'s value unless ``ok``: ``why`` is ': what is allowed' or ' with
        <the other key>: why not'."""
        if not ok:
            shown = shown or f"{key}={_show(OmegaConf.select(cfg, key))}"
            raise ConfigError(f"{shown} is invalid{why}.")

    lanes = isinstance(cfg.seed, ListConfig)
    seeds = [  # an integer-valued float is an int here too
        int(s) if isinstance(s, float) and s.is_integer() else s
        for s in (cfg.seed if lanes else [cfg.seed])
    ]
    need(
        len(seeds) >= 1
        and all(type(s) is int and 0 <= s < SEEDS for s in seeds)
        and len(set(seeds)) == len(seeds),
        "seed",
        f": {SEED_RULE}",
    )
    cfg.seed = seeds if lanes else seeds[0]

    k = cfg.algo.steps
    need(cfg.batch_size >= k, "batch_size", f": it must be >= algo.steps ({k}), its gradient steps")
    need(
        cfg.batch_size <= cfg.buffer.size,
        "batch_size",
        f": it must be <= buffer.size ({cfg.buffer.size}), or no iteration ever runs",
    )
    start = cfg.replay_start_frames
    need(
        start is None or cfg.batch_size <= start <= cfg.buffer.size,
        "replay_start_frames",
        f": it must be null or in [batch_size, buffer.size] ([{cfg.batch_size}, "
        f"{cfg.buffer.size}]): an iteration draws batch_size transitions, and the buffer "
        "holds at most buffer.size",
    )
    need(
        cfg.exploration.eps_end <= cfg.exploration.eps_init,
        "exploration.eps_init",
        f": it must be >= exploration.eps_end ({cfg.exploration.eps_end:g})",
    )
    for node, base, example in (
        ("network", nn.Module, "torchrl.modules.MLP"),
        ("algo.loss", LossModule, "torchrl.objectives.DQNLoss"),
        ("algo.backward_loss", LossModule, "torchrl_dqbs.objectives.SARSALoss"),
        ("algo.sampler", Sampler, "torchrl_dqbs.samplers.BackwardSampler"),
        ("buffer.sampler", Sampler, "torchrl_dqbs.samplers.BackwardSampler"),
        ("algo.transform", Transform, "torchrl.envs.transforms.MultiStepTransform"),
    ):
        value = OmegaConf.select(cfg, node)
        if value is None and node in ("algo.backward_loss", "algo.sampler", "algo.transform"):
            continue  # null: step 0's loss module; the buffer's sampler; no transform
        found = target_class(value) if isinstance(value, DictConfig) else None
        need(
            found is not None and issubclass(found, base),
            f"{node}._target_",
            f": the import path of a {'network' if base is nn.Module else base.__name__} class "
            f"(e.g. {example})",
            shown=f"{node}._target_={_show(value.get('_target_') if isinstance(value, DictConfig) else value)}",
        )
    # a buffer has priorities where its sampler is TorchRL's PrioritizedSampler (or a subclass)
    sampler = target_class(cfg.algo.sampler if cfg.algo.sampler is not None else cfg.buffer.sampler)
    prioritized = issubclass(sampler, PrioritizedSampler)
    unprioritized = (  # why the buffer's priorities would go unused
        f"algo={cfg.algo.name} draws with its own sampler, {sampler.__name__}, which has no "
        "priorities: use buffer=random"
        if cfg.algo.sampler is not None
        else "only the prioritized buffers have priorities"
    )
    for name in ("alpha", "beta", "eps"):
        need(
            (cfg.buffer[name] is not None) == prioritized,
            f"buffer.{name}",
            f": it must be a number with buffer={cfg.buffer.name}"
            if prioritized
            else f" with buffer={cfg.buffer.name}: {unprioritized}",
        )
    if cfg.buffer.writer is not None:  # the paper code's eviction, the one writer conf/ has
        need(
            cfg.buffer.alpha > 0,
            "buffer.alpha",
            ": it must be > 0 with buffer=paper_prioritized (its eviction reads p ** alpha)",
        )
    need(
        cfg.device == "cpu" or re.fullmatch(r"cuda(:\d+)?", cfg.device) is not None,
        "device",
        ": cpu or cuda[:N]",
    )
    need(
        cfg.device == "cpu" or torch.cuda.is_available(),
        "device",
        ": no CUDA device is available here",
    )
    # env.make's module may register env.id on import (torchrl_dqbs.train.minatar_env does)
    make = str(cfg.env.make.get("_target_") if isinstance(cfg.env.make, DictConfig) else None)
    try:
        importlib.import_module(make.rpartition(".")[0] or make)
    except ImportError as err:
        raise ConfigError(f"env.make._target_={make!r} cannot be imported: {err}.") from None
    need(cfg.env.id in gym.registry, "env.id", ": not a registered gymnasium env")
    # what lanes (seed=[...]) cannot do
    need(not lanes or cfg.device == "cpu", "device", " with lanes (seed=[...]): lanes run on cpu")
    need(
        not lanes or cfg.logger.backend != "wandb",
        "logger",
        " with lanes (seed=[...]): one process would hold a wandb run per lane; use "
        "logger=csv or logger=tensorboard",
        shown="logger=wandb",
    )


def target_class(node: DictConfig) -> type | None:
    """The class a ``_target_`` node names, or None where it names none."""
    try:  # importlib, not hydra.utils.get_class: that one logs its own lines on a failure
        module, _, name = str(node.get("_target_")).rpartition(".")
        found = getattr(importlib.import_module(module), name)
    except Exception:  # whatever importing a user's name raises
        return None
    return found if isinstance(found, type) else None


def lane_seeds(cfg: DictConfig) -> list | None:
    """The lanes' seeds when ``seed`` is a list, else None (a single run)."""
    return list(cfg.seed) if isinstance(cfg.seed, (ListConfig, list, tuple)) else None


def lane_config(cfg: DictConfig, seed: int) -> DictConfig:
    """The config of the single run a lane is."""
    lane = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
    lane.seed = seed
    return lane
