"""Plumbing shared by the Hydra recipes: config checks, checkpoints, resume checks, seeds,
loggers and the evaluation table (:class:`~sbp_rl.errors.ConfigError` is what they raise).

Everything here reads a composed Hydra config (an ``omegaconf.DictConfig``) or plain values; none
of it builds an env or a model.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict.utils import NestedKey

from sbp_rl._io import atomic_write
from sbp_rl.checkpoint import latest_checkpoint, list_checkpoints
from sbp_rl.errors import ConfigError
from sbp_rl.paths import resolve_path

if TYPE_CHECKING:
    from sbp_rl.run_logger import RunLogger

__all__ = [
    "EVAL_OVERRIDES",
    "SEED_MAX",
    "check_seed_list",
    "eval_only_config",
    "check_device",
    "check_fresh_checkpoint_dir",
    "check_known_keys",
    "check_resume",
    "check_values",
    "video_paths",
    "config_differences",
    "derived_seed",
    "make_logger",
    "nested_key",
    "resolve_checkpoint",
    "resolve_device",
    "timer_means",
    "write_json",
    "write_hydra_record",
]


def nested_key(name: str) -> NestedKey:
    """A config's ``/``-separated entry name as a TensorDict key.

    Args:
        name (str): ``"agent/qpos"`` or ``"observation"``.

    Returns:
        ``("agent", "qpos")``; a single name stays a string.

    Raises:
        ConfigError: for an empty name.

    Examples:
        >>> nested_key("agent/qpos"), nested_key("observation")
        (('agent', 'qpos'), 'observation')
    """
    parts = tuple(p for p in str(name).split("/") if p)
    if not parts:
        raise ConfigError(f"empty observation key {name!r}")
    return parts[0] if len(parts) == 1 else parts


def resolve_checkpoint(path: str | os.PathLike, what: str) -> Path:
    """A checkpoint file, or the newest checkpoint of a folder (:mod:`sbp_rl.checkpoint` names).

    Args:
        path (str or PathLike): a file or a folder, resolved by :func:`resolve_path`.
        what (str): the config key that gave ``path``, named in the error.

    Raises:
        ConfigError: no such file, or a folder without checkpoints.

    Examples:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp())
        >>> try:
        ...     resolve_checkpoint(folder, "eval.checkpoint")
        ... except ConfigError as err:
        ...     print(str(err).split(" in folder")[0])
        eval.checkpoint: no checkpoint file
    """
    path = resolve_path(path)
    if path.is_dir():
        latest = latest_checkpoint(path)
        if latest is None:
            raise ConfigError(f"{what}: no checkpoint file in folder {str(path)!r}")
        return latest
    if not path.is_file():
        raise ConfigError(f"{what}: no checkpoint at {str(path)!r}")
    return path


SEED_MAX = 2**32 - 1
"""The largest seed (numpy's and the env's generators take 32-bit seeds)."""


def check_seed_list(cfg: DictConfig, key: str) -> None:
    """Check that ``key`` holds a list of integer seeds in ``[0, SEED_MAX]``, before any work
    (an evaluation seed of -5 would otherwise fail after the whole training).

    Raises:
        ConfigError: naming the key and the bad entries.

    Examples:
        >>> try:
        ...     check_seed_list(OmegaConf.create({"eval": {"seeds": [1, -5]}}), "eval.seeds")
        ... except ConfigError as err:
        ...     print(err)
        eval.seeds must hold integers in [0, 4294967295], got [-5]
    """
    values = OmegaConf.select(cfg, key)
    if values is None or isinstance(values, str | int | float):
        raise ConfigError(f"{key} must be a list of integer seeds, got {values!r}")
    bad = [
        v for v in values if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= SEED_MAX
    ]
    if bad:
        raise ConfigError(f"{key} must hold integers in [0, {SEED_MAX}], got {bad}")


def check_values(
    cfg: DictConfig,
    rules: Mapping[str, tuple[type, float | None, float | None]],
    optional: Sequence[str] = (),
) -> None:
    """Check that each key of ``rules`` holds a number of its type within ``[lo, hi]`` (``None``:
    unbounded), before any work: ``collector.total_frames=abc`` or ``loss.gamma=2.0`` fail here,
    naming the key, not deep inside a run. Keys in ``optional`` may also be null.

    Raises:
        ConfigError: naming the first bad key and its value.

    Examples:
        >>> cfg = OmegaConf.create({"loss": {"gamma": 2.0}})
        >>> try:
        ...     check_values(cfg, {"loss.gamma": (float, 0.0, 1.0)})
        ... except ConfigError as err:
        ...     print(err)
        loss.gamma must be a number in [0.0, 1.0], got 2.0
    """
    for key, (kind, lo, hi) in rules.items():
        value = OmegaConf.select(cfg, key)
        if value is None and key in optional:
            continue
        numeric = isinstance(value, int | float) and not isinstance(value, bool)
        ok = numeric and (kind is float or isinstance(value, int))
        ok = ok and (lo is None or value >= lo) and (hi is None or value <= hi)
        ok = ok and (kind is int or np.isfinite(value))
        if not ok:
            what = "an integer" if kind is int else "a number"
            span = f" in [{lo}, {hi}]" if hi is not None else f" >= {lo}" if lo is not None else ""
            raise ConfigError(f"{key} must be {what}{span}, got {value!r}")


def check_known_keys(cfg: DictConfig, recipe: str) -> None:
    """Refuse keys that the recipe's schema (:data:`sbp_rl.train.schemas.SCHEMAS`) does not
    declare: Hydra's ``+key=value`` adds any key, so ``+loss.gama=0.5`` would run with the
    default ``gamma`` and say nothing. Free-form groups (``env.kwargs``, a ``dict`` field)
    take any key.

    Raises:
        ConfigError: naming each unknown key, with the declared key it is closest to.

    Examples:
        >>> cfg = OmegaConf.create({"loss": {"gama": 0.5}})
        >>> try:
        ...     check_known_keys(cfg, "ppo")
        ... except ConfigError as err:
        ...     print(err)
        unknown config key loss.gama (did you mean loss.gamma?)
    """
    import difflib

    from sbp_rl.train.schemas import SCHEMAS

    unknown: list[tuple[str, list[str]]] = []

    def walk(node: Any, ref: Any, prefix: str) -> None:
        if ref._metadata.object_type in (None, dict):  # a free-form dict: any key
            return
        declared = list(ref.keys())  # (`in` on a DictConfig is False for a MISSING value)
        for key in node.keys() if isinstance(node, DictConfig) else ():
            if key not in declared:
                near = difflib.get_close_matches(str(key), [str(k) for k in declared], 1)
                unknown.append((f"{prefix}{key}", [f"{prefix}{k}" for k in near]))
                continue
            child, schema = node._get_node(key), ref._get_node(key)
            if isinstance(child, DictConfig) and isinstance(schema, DictConfig):
                walk(child, schema, f"{prefix}{key}.")

    walk(cfg, OmegaConf.structured(SCHEMAS[recipe]), "")
    if unknown:
        parts = [f"{k} (did you mean {n[0]}?)" if n else k for k, n in unknown]
        keys = "keys" if len(parts) > 1 else "key"
        raise ConfigError(f"unknown config {keys} {', '.join(parts)}")


def check_device(key: str, device: str | None) -> None:
    """Refuse a CUDA ``device`` on a machine without one (naming ``key``), before any work.

    Examples:
        >>> check_device("optim.device", "cpu")
    """
    if device and str(device).startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"{key}={device!r}, but this machine has no CUDA device (use cpu)")
    if device:
        try:
            torch.device(device)
        except RuntimeError as err:
            raise ConfigError(f"{key}: {err}") from err


def write_hydra_record(cfg: DictConfig, folder: str | os.PathLike = ".hydra") -> None:
    """Write what Hydra records in a run dir (``config.yaml``: the run's config, ``hydra.yaml``,
    ``overrides.yaml``) into ``folder``, once the run owns the dir.

    The recipes set ``hydra.output_subdir: null`` so that Hydra writes nothing there before the
    run's lock and resume checks: a refused launch (a second run, ``seed=7`` against a seed-0
    checkpoint) then leaves the live run's record as it was, where Hydra would have rewritten it
    with the refused command's config. Each file is replaced atomically.
    """
    from hydra.core.hydra_config import HydraConfig

    hydra_cfg = HydraConfig.instance().cfg
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    texts = {
        "config.yaml": OmegaConf.to_yaml(cfg),
        "hydra.yaml": OmegaConf.to_yaml(hydra_cfg),
        "overrides.yaml": OmegaConf.to_yaml(hydra_cfg.hydra.overrides.task),
    }
    for name, text in texts.items():
        atomic_write(folder / name, lambda tmp, text=text: Path(tmp).write_text(text))


def check_fresh_checkpoint_dir(folder: str | os.PathLike, resume: bool) -> None:
    """Refuse to start a run afresh in a ``checkpoint.dir`` that holds an earlier run's
    checkpoints (its rotation would delete them, or a later resume would continue the wrong run).

    Also makes sure checkpoints can be written there at all (a read-only or impossible folder
    failed only at the first save, after a batch of work).

    Raises:
        ConfigError: ``resume`` is false and ``folder`` holds checkpoints, or ``folder`` cannot
            be written.

    Examples:
        >>> import tempfile
        >>> check_fresh_checkpoint_dir(tempfile.mkdtemp(), resume=False)  # empty: fine
    """
    import tempfile

    try:
        Path(folder).mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as err:
        raise ConfigError(
            f"checkpoint.dir {os.fspath(folder)!r} cannot be written ({type(err).__name__}: "
            f"{err.strerror or err})"
        ) from err
    if resume:
        return
    found = list_checkpoints(folder)
    if found:
        names = ", ".join(p.name for p in found[-3:])
        raise ConfigError(
            f"checkpoint.dir {os.fspath(folder)!r} holds {len(found)} checkpoints of an earlier "
            f"run ({names}); set checkpoint.resume=true to continue it, or start in another run "
            "dir (hydra.run.dir=...)"
        )


def config_differences(
    saved: Mapping[str, Any],
    now: Mapping[str, Any],
    groups: Sequence[str],
    ignore: Sequence[str] = (),
    added: Mapping[str, Any] | None = None,
) -> list[str]:
    """Every leaf of the config ``groups`` that differs between two plain config dicts.

    Args:
        saved (Mapping): the config a checkpoint was written with.
        now (Mapping): this run's config.
        groups (sequence of str): the top-level groups compared.
        ignore (sequence of str): dotted keys left out (e.g. ``"optim.total_steps"``). Defaults
            to none.
        added (Mapping, optional): dotted keys added to the config since some checkpoints were
            written, each with the value those runs had in effect; where ``saved`` lacks one, it
            counts as that value. Defaults to none.

    Returns:
        ``"key: checkpoint <old>, now <new>"`` per difference, in key order.

    Examples:
        >>> old = {"optim": {"lr": 0.1, "total_steps": 10}, "seed": 1}
        >>> new = {"optim": {"lr": 0.2, "total_steps": 20}, "seed": 1}
        >>> config_differences(old, new, ["seed", "optim"], ignore=["optim.total_steps"])
        ['optim.lr: checkpoint 0.1, now 0.2']
        >>> new = {"optim": {"lr": 0.1, "total_steps": 10, "warmup": 0}, "seed": 1}
        >>> config_differences(old, new, ["optim"]), config_differences(
        ...     old, new, ["optim"], added={"optim.warmup": 0})
        (['optim.warmup: checkpoint None, now 0'], [])
    """
    skipped, added = set(ignore), dict(added or {})
    diffs: list[str] = []

    def walk(a: Any, b: Any, prefix: str) -> None:
        if prefix in skipped:
            return
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            for k in sorted(set(a) | set(b)):
                key = f"{prefix}.{k}" if prefix else k
                walk(a[k] if k in a else added.get(key), b.get(k), key)
        elif a != b:
            diffs.append(f"{prefix}: checkpoint {a!r}, now {b!r}")

    for group in groups:
        walk(saved.get(group), now.get(group), group)
    return diffs


def check_resume(
    cfg: DictConfig,
    saved: Mapping[str, Any],
    path: str | os.PathLike,
    groups: Sequence[str],
    ignore: Sequence[str] = (),
    added: Mapping[str, Any] | None = None,
) -> None:
    """Refuse to resume from a checkpoint written with another config where it matters.

    Args:
        cfg (DictConfig): this run's config.
        saved (Mapping): the checkpoint's state; its ``"config"`` entry is compared.
        path (str or PathLike): the checkpoint file (named in the error).
        groups (sequence of str): the config groups that must not change.
        ignore (sequence of str): dotted keys that may change (see :func:`config_differences`).
        added (Mapping, optional): keys newer than some checkpoints, with the value those
            runs had in effect (see :func:`config_differences`).

    Raises:
        ConfigError: listing every difference.

    Examples:
        >>> cfg = OmegaConf.create({"seed": 2})
        >>> try:
        ...     check_resume(cfg, {"config": {"seed": 1}}, "ckpt.pt", ["seed"])
        ... except ConfigError as err:
        ...     print(err)
        checkpoint.resume=true: 'ckpt.pt' was written with another config: seed: checkpoint 1, now 2
    """
    now = OmegaConf.to_container(cfg, resolve=True)
    diffs = config_differences(saved["config"], now, groups, ignore, added)
    if diffs:
        raise ConfigError(
            f"checkpoint.resume=true: {str(path)!r} was written with another config: "
            + "; ".join(diffs)
        )


def derived_seed(*entropy: int) -> int:
    """A seed drawn from ``entropy`` (e.g. ``(seed, iteration)`` or ``(seed, rank, step)``).

    Different tuples give independent streams, and the same tuple gives the same seed on every
    machine, so a run that resumes at batch ``i`` draws what the uninterrupted run drew.

    Examples:
        >>> derived_seed(0, 1) == derived_seed(0, 1) != derived_seed(0, 2)
        True
        >>> 0 <= derived_seed(7, 0, 3) < 2**32
        True
    """
    return int(np.random.SeedSequence([int(e) for e in entropy]).generate_state(1)[0])


def resolve_device(device: str | None) -> torch.device:
    """A config's device entry: empty means ``cuda`` when available, else ``cpu``.

    Examples:
        >>> resolve_device("cpu")
        device(type='cpu')
        >>> resolve_device(None).type in ("cpu", "cuda")
        True
    """
    if not device:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def make_logger(
    cfg: DictConfig,
    prefix: str,
    run_name: str,
    logger_name: str,
    state: Mapping[str, Any] | None = None,
) -> RunLogger | None:
    """The run's :class:`~sbp_rl.run_logger.RunLogger`: TorchRL's CSV logger always, plus
    ``logger.backend`` when it names another (``wandb``, ``tensorboard``); ``None``
    when it is empty. A fresh run logs its resolved config (the hyperparameters) once.

    Args:
        cfg (DictConfig): the run's config; reads ``logger.backend``, and for W&B
            ``logger.offline``, ``project`` and ``group``.
        prefix (str): the experiment name's prefix (``"PPO"``, ``"BC"``).
        run_name (str): the rest of the experiment name (a unique suffix is added).
        logger_name (str): the loggers' folder in the run dir (``"ppo_logging"``).
        state (Mapping, optional): a :meth:`RunLogger.state_dict` (or, from older checkpoints,
            one logger's), to resume the loggers (their name and counters; the folder is always
            ``logger_name`` in the current directory). Defaults to ``None``.

    Examples:
        >>> cfg = OmegaConf.create({"logger": {"backend": ""}})
        >>> print(make_logger(cfg, "PPO", "run", "ppo_logging"))
        None
    """
    from torchrl.record.loggers import generate_exp_name, get_logger

    from sbp_rl.run_logger import RunLogger

    backend = cfg.logger.backend
    if not backend:
        return None
    states: dict[str, Any] = {"csv": None, "backend": None}
    if state is not None and "exp_name" in state:  # one logger's state (older checkpoints)
        states["csv" if backend == "csv" else "backend"] = state
    elif state is not None:
        states.update(state)
    for key, value in states.items():
        if value is not None and value.get("log_dir") is not None:
            # this run's own folder: a run that continues another from a copied checkpoint (or
            # a moved run dir) logs beside its checkpoints, not where the state was saved
            states[key] = {**value, "log_dir": os.path.abspath(logger_name)}
    saved = states["csv"] or states["backend"]
    name = saved["exp_name"] if saved else generate_exp_name(prefix, run_name)
    csv = get_logger("csv", logger_name=logger_name, experiment_name=name, state_dict=states["csv"])
    other = None
    if backend != "csv":
        wandb_kwargs = {
            "offline": OmegaConf.select(cfg, "logger.offline"),
            "project": OmegaConf.select(cfg, "logger.project"),
            "group": OmegaConf.select(cfg, "logger.group"),
        }
        other = get_logger(
            backend,
            logger_name=logger_name,
            experiment_name=name,
            state_dict=states["backend"],
            wandb_kwargs=wandb_kwargs,
        )
    logger = RunLogger(csv, other)
    if states["csv"] is not None:
        _rewind_csv(csv)
    if state is None:
        logger.log_hparams(OmegaConf.to_container(cfg, resolve=True))
    return logger


def video_paths(cfg: DictConfig, split: str, step: int) -> list[Path]:
    """The mp4 files an evaluation of ``split`` at ``step`` records (``eval.video``): the first
    ``eval.video_episodes`` episodes, in ``videos/`` of the run dir; none when it is off.

    Examples:
        >>> cfg = OmegaConf.create({"eval": {"video": True, "video_episodes": 2}})
        >>> [p.as_posix() for p in video_paths(cfg, "ood", 2000)]
        ['videos/ood_000002000_0.mp4', 'videos/ood_000002000_1.mp4']
    """
    if not OmegaConf.select(cfg, "eval.video", default=False):  # configs saved before it: off
        return []
    count = OmegaConf.select(cfg, "eval.video_episodes", default=1)
    return [Path("videos") / f"{split}_{step:09d}_{k}.mp4" for k in range(count)]


def _rewind_csv(logger: Any) -> None:
    """Cut a resumed CSV logger's files back to the rows its checkpointed state holds.

    The CSV logger appends, so the rows logged between the checkpoint and an interruption would
    otherwise appear twice once the resumed run logs them again.
    """
    from torchrl.record.loggers.csv import CSVLogger

    if not isinstance(logger, CSVLogger):
        return
    experiment = logger.experiment
    folder = Path(experiment.log_dir) / "scalars"
    for path in sorted(folder.rglob("*.csv")) if folder.is_dir() else ():  # before writing
        name = path.relative_to(folder).with_suffix("").as_posix()
        rows = "".join(
            f"{step},{float(value)}\n" for step, value in experiment.scalars.get(name, [])
        )
        atomic_write(path, lambda tmp, rows=rows: Path(tmp).write_text(rows), suffix=".csv")


EVAL_OVERRIDES = ("eval", "logger", "seed")
"""Config groups (and keys) that a command line may change in an evaluation-only run."""


def eval_only_config(
    cfg: DictConfig,
    saved_config: Mapping[str, Any],
    overrides: Sequence[str],
    checkpoint: Path,
    conditions: Sequence[str] = (),
) -> DictConfig:
    """The config of an evaluation-only run (``eval.checkpoint``): the checkpoint's own config,
    with the command line's ``eval.*``, ``logger.*`` and ``seed`` overrides on top, and those of
    the keys in ``conditions`` (the recipe's conditions of evaluation that leave the weights'
    inputs as trained, e.g. ``env.kwargs`` or ``mapping.mode``: a key and all keys below it).

    Keys added to ``config.yaml`` after the checkpoint was written take their defaults, so older
    checkpoints stay readable. ``hydra.*`` overrides never reach the job's config (Hydra applies
    them itself). Any other override is refused: the env and the model must be the ones the
    weights were trained with.

    Args:
        cfg (DictConfig): the config composed from ``config.yaml`` and the command line.
        saved_config (Mapping): the ``"config"`` entry of the checkpoint.
        overrides (sequence of str): the command line's task overrides
            (``HydraConfig.get().overrides.task``).
        checkpoint (Path): the checkpoint file; ``eval.checkpoint`` is set to it.

    Raises:
        ConfigError: for an override outside ``eval.*``, ``logger.*``, ``seed`` and ``conditions``.
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parsed = OverridesParser.create().parse_overrides(list(overrides))
    keys = [o.key_or_group for o in parsed]

    def allowed(key: str) -> bool:
        return key.split(".")[0] in EVAL_OVERRIDES or any(
            key == c or key.startswith(c + ".") for c in conditions
        )

    refused = [o for o, k in zip(overrides, keys, strict=True) if not allowed(k)]
    if refused:
        also = "".join(f", {c}" for c in conditions)
        raise ConfigError(
            f"eval.checkpoint: the env and the model are rebuilt from the config saved in "
            f"{str(checkpoint)!r}; only eval.*, logger.*, seed{also} and hydra.* overrides "
            f"apply, not {refused}"
        )
    merged = OmegaConf.to_container(cfg, resolve=True)

    def overlay(into: dict, saved: Mapping[str, Any]) -> None:
        for key, value in saved.items():
            if isinstance(value, Mapping) and isinstance(into.get(key), dict) and key != "kwargs":
                overlay(into[key], value)
            else:
                into[key] = value

    overlay(merged, dict(saved_config))
    out = OmegaConf.create(merged)
    for key in dict.fromkeys(keys):
        OmegaConf.update(out, key, OmegaConf.select(cfg, key), merge=False)
    out.eval.checkpoint = str(checkpoint)
    OmegaConf.set_struct(out, True)
    return out


def timer_means(prefix: str = "time") -> dict[str, float]:
    """Seconds per call of TorchRL's ``timeit`` timers that ran since the last ``timeit.erase()``,
    keyed ``<prefix>/<name>``: an erased timer that has not run again is left out (``todict``
    reports it as 0.0 s, which a logger would plot as a measurement).

    Examples:
        >>> from torchrl._utils import timeit
        >>> timeit.erase()
        >>> with timeit("doc/step"):
        ...     pass
        >>> "time/doc/step" in timer_means()
        True
        >>> timeit.erase()
        >>> "time/doc/step" in timer_means()
        False
    """
    from torchrl._utils import timeit

    totals = timeit.todict(percall=False)
    return {f"{prefix}/{k}": v for k, v in timeit.todict().items() if totals[k] > 0}


def write_json(path: str | os.PathLike, data: Any) -> Path:
    """Write ``data`` as indented JSON (and a final newline), atomically; parents are created.

    Examples:
        >>> import tempfile
        >>> out = write_json(Path(tempfile.mkdtemp()) / "run" / "summary.json", {"episodes": 2})
        >>> print(out.read_text(), end="")
        {
          "episodes": 2
        }
    """

    def write(tmp: str) -> None:
        with open(tmp, "w") as f:
            json.dump(data, f, indent=2)
            f.write("\n")

    return atomic_write(path, write)
