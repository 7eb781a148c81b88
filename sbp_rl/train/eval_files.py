"""``eval.json``, the evaluation summary every policy recipe writes and ``recipes/evaluate``
reads: its metrics, splits and method names (the rows of the paper's tables), and a markdown view.

Examples:
    >>> import tempfile
    >>> out = Path(tempfile.mkdtemp()) / "eval.json"
    >>> metrics = {f"eval/id/{m}": 1.0 for m in METRICS}
    >>> _ = write_eval_json(out, "Map-BC", "PickCube-v1", metrics, None, train_steps=4)
    >>> read_eval_json(out).metrics["eval/id/reward"]
    1.0
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sbp_rl.runs import write_json

__all__ = [
    "ADDED_METRICS",
    "BC_METHODS",
    "METRICS",
    "PROPRIOCEPTIVE_KEYS",
    "RANDOM",
    "SPLITS",
    "TABLES",
    "EvalFileError",
    "Result",
    "eval_table",
    "ppo_method_name",
    "read_eval_json",
    "table_of",
    "write_eval_json",
]


class EvalFileError(ValueError):
    """An ``eval.json`` that cannot be used; the message names the file and what is wrong."""


BC_METHODS = {
    "map_bc": "Map-BC",
    "image_bc": "Image-BC",
    "point_cloud": "Point Cloud",
    "uplifted": "Uplifted",
    "proprio_bc": "Proprio-BC",
}
"""BC's ``model.method`` -> the method's name in tables and ``eval.json``."""

TABLES: dict[str, tuple[str, ...]] = {
    "Table I: behaviour cloning": ("Map-BC", "Image-BC", "Point Cloud", "Uplifted", "Proprio-BC"),
    "Table II: reinforcement learning": (
        "Privileged state",
        "No map",
        "Image-RL",
        "Map-RL (offline)",
        "Map-RL (online)",
    ),
}
"""The paper's tables and their method rows, in the paper's order."""

RANDOM = "Random policy"
"""Row name of the uniform random policy (from ``eval/{split}/random/...`` entries)."""

SPLITS = ("id", "ood")
"""Evaluation names of eval.json: the training split and the novel-scene split."""

METRICS = ("success_once", "success_at_end", "reward", "episodes")
"""Metrics every evaluated split of eval.json carries."""

ADDED_METRICS = ("reward_per_step",)
"""Metrics that eval.json files written since they were added carry (older files lack them):
``reward_per_step`` is the paper's ER, the return divided by the episode's steps."""

PROPRIOCEPTIVE_KEYS = ("extra/tcp_pose", "extra/is_grasped")
"""State entries outside ``agent/`` that a robot measures itself (with ``agent/*``, proprioception)."""


def ppo_method_name(config: Mapping[str, Any]) -> str | None:
    """The method a PPO run's config trains, named by what its policy observes.

    Stage 2 reads the map token: ``Map-RL (offline)`` or ``Map-RL (online)`` (``Token follower
    (offline)`` when ``eval.policy`` is the scripted follower of that token). Stage 1 does not:
    ``Image-RL`` when the policy reads images (``model.use_image``), ``Privileged state`` when
    its state holds more than proprioception (``agent/*``, :data:`PROPRIOCEPTIVE_KEYS`; a
    ``null`` ``model.state_keys`` in ``obs_mode=state`` is the whole flat state, object poses
    included), else ``No map``. ``None`` for a config that is not a PPO run's.

    Examples:
        >>> ppo_method_name({"curriculum": {"stage": 2}, "mapping": {"mode": "online"}})
        'Map-RL (online)'
        >>> ppo_method_name({"curriculum": {"stage": 2}, "mapping": {"mode": "offline"},
        ...                  "eval": {"policy": "token_follower"}})
        'Token follower (offline)'
        >>> model = {"use_image": False, "state_keys": ["agent/qpos", "extra/tcp_pose"]}
        >>> ppo_method_name({"curriculum": {"stage": 1}, "model": model})
        'No map'
        >>> model["state_keys"].append("extra/red_cube_pose")
        >>> ppo_method_name({"curriculum": {"stage": 1}, "model": model})
        'Privileged state'
        >>> ppo_method_name({"curriculum": {"stage": 1}, "model": {"use_image": True}})
        'Image-RL'
    """
    if not config or "curriculum" not in config:
        return None
    stage = config["curriculum"].get("stage")
    if stage == 2:
        mode = (config.get("mapping") or {}).get("mode")
        follows = (config.get("eval") or {}).get("policy") == "token_follower"
        name = "Token follower" if follows else "Map-RL"
        return f"{name} ({mode})" if mode in ("offline", "online") else None
    if stage != 1:
        return None
    model = config.get("model") or {}
    if model.get("use_image"):
        return "Image-RL"
    keys = model.get("state_keys")
    if keys is None:
        obs_mode = (config.get("env") or {}).get("obs_mode", "state")
        return "Privileged state" if obs_mode == "state" else "No map"
    own = [k for k in keys if k.startswith("agent/") or k in PROPRIOCEPTIVE_KEYS]
    return "No map" if len(own) == len(keys) else "Privileged state"


def eval_table(metrics: Mapping[str, float]) -> str:
    """An evaluation as a markdown table: one row per split (and per split's random baseline).

    Args:
        metrics (Mapping): ``eval/{name}/{metric}`` and ``eval/{name}/random/{metric}`` entries,
            with metrics ``success_once``, ``success_at_end``, ``reward`` and ``episodes``
            (others are ignored).

    Examples:
        >>> m = {"eval/id/success_once": 0.5, "eval/id/success_at_end": 0.25,
        ...      "eval/id/reward": 3.0, "eval/id/episodes": 4}
        >>> print(eval_table(m))
        | scenes | SR (once) | SR (at end) | ER | episodes |
        |---|---|---|---|---|
        | id | 0.500 | 0.250 | 3.000 | 4 |
    """
    rows = sorted({k.split("/")[1] + ("/random" if "/random/" in k else "") for k in metrics})
    lines = ["| scenes | SR (once) | SR (at end) | ER | episodes |", "|---|---|---|---|---|"]
    for row in rows:
        name, _, rnd = row.partition("/")
        p = f"eval/{name}/" + (f"{rnd}/" if rnd else "")
        lines.append(
            f"| {row} | {metrics[p + 'success_once']:.3f} | {metrics[p + 'success_at_end']:.3f} "
            f"| {metrics[p + 'reward']:.3f} | {metrics[p + 'episodes']} |"
        )
    return "\n".join(lines)


def write_eval_json(
    path: str | os.PathLike,
    method: str,
    task: str,
    metrics: Mapping[str, float],
    checkpoint: str | os.PathLike | None,
    episodes: Mapping[str, Mapping[str, list[float]]] | None = None,
    execution: str | None = None,
    **counts: int,
) -> Path:
    """Write a run's evaluation summary, ``eval.json``: one flat JSON object, atomically.

    Keys, in order: ``method``, ``task``, the ``eval/{split}[/random]/{metric}`` entries of
    ``metrics``, each of ``counts`` (``collected_frames=...``, ``train_steps=...``) and
    ``checkpoint`` (the absolute path of the evaluated checkpoint, or ``None`` when its weights
    were not saved) and, when given, ``episodes``: each evaluation's per-episode outcomes
    (:attr:`sbp_rl.train.evaluation.EvalStats.episodes`, ``{"id": {"success_at_end": [...],
    ...}, "id/random": ...}``), which the studies' intervals resample, and ``execution``: how
    the policy's actions were executed (ACT: ``"first action"`` of each chunk, the paper's, or
    ``"temporal ensemble"``).

    Examples:
        >>> import json, tempfile
        >>> out = Path(tempfile.mkdtemp()) / "eval.json"
        >>> _ = write_eval_json(out, "Map-BC", "PickCube-v1", {"eval/id/reward": 1.5}, None,
        ...                     train_steps=4)
        >>> json.loads(out.read_text())
        {'method': 'Map-BC', 'task': 'PickCube-v1', 'eval/id/reward': 1.5, 'train_steps': 4, 'checkpoint': None}
    """
    bad = [k for k, v in metrics.items() if not math.isfinite(float(v))]
    bad += [
        f"episodes/{name}/{metric}"
        for name, outcomes in (episodes or {}).items()
        for metric, values in outcomes.items()
        if not all(math.isfinite(float(v)) for v in values)
    ]
    if bad:  # JSON has no NaN: a file with one would only fail the study's tables later
        raise ValueError(f"write_eval_json: {os.fspath(path)!r}: {bad} are NaN or infinite")
    summary: dict[str, Any] = {"method": method, "task": task, **metrics}
    summary.update({name: int(value) for name, value in counts.items()})
    summary["checkpoint"] = None if checkpoint is None else str(Path(checkpoint).resolve())
    if execution is not None:
        summary["execution"] = str(execution)
    if episodes:
        summary["episodes"] = {k: dict(v) for k, v in episodes.items()}
    return write_json(path, summary)


@dataclass(frozen=True)
class Result:
    """One evaluated run: its row, its column and the flat ``eval/...`` metrics of its eval.json."""

    source: Path
    method: str
    task: str
    metrics: dict[str, float]


def read_eval_json(
    path: Path,
    *,
    method: str | None = None,
    task: str | None = None,
    config: Mapping[str, Any] | None = None,
) -> Result:
    """Read and check one eval.json (the recipes' shared format).

    ``method`` and ``task`` (a run entry's) override the file's; when the file lacks them, a PPO
    run's config gives them (``curriculum.stage`` and ``mapping.mode``; ``env.env_id``). Every
    evaluated split (``eval/id/...``, ``eval/ood/...`` and their ``random/`` baselines) must carry
    all of :data:`METRICS`, and ``eval/id/`` must be there.
    """

    def refuse(constant: str) -> None:  # json accepts NaN and Infinity, which JSON has not
        raise ValueError(f"{constant} is not a JSON number")

    try:
        data = json.loads(Path(path).read_text(), parse_constant=refuse)
    except (OSError, ValueError) as err:  # JSONDecodeError is a ValueError
        raise EvalFileError(f"{str(path)!r}: not a readable eval.json ({err})") from err
    if not isinstance(data, dict):
        raise EvalFileError(f"{str(path)!r}: eval.json must hold one JSON object")
    method = method or data.get("method") or ppo_method_name(config)
    task = task or data.get("task") or ((config or {}).get("env") or {}).get("env_id")
    missing = [k for k, v in (("method", method), ("task", task)) if not v]
    groups = sorted(
        {k.rsplit("/", 1)[0] for k in data if k.startswith("eval/") and k.count("/") >= 2}
    )
    if "eval/id" not in groups:
        missing.append("eval/id/*")
    missing += [f"{g}/{m}" for g in groups for m in METRICS if f"{g}/{m}" not in data]
    if missing:
        raise EvalFileError(f"{str(path)!r}: eval.json lacks the keys {missing}")
    unknown = [g for g in groups if g.split("/")[1] not in SPLITS]
    if unknown:
        raise EvalFileError(
            f"{str(path)!r}: unknown evaluation names {unknown}; eval.json has eval/<name>/... "
            f"for name in {SPLITS}"
        )
    table_of(method, where=str(path))
    bad = [
        k
        for k, v in data.items()
        if k.startswith("eval/") and (isinstance(v, bool) or not isinstance(v, int | float))
    ]
    if bad:
        raise EvalFileError(f"{str(path)!r}: eval.json metrics {bad} are not numbers")
    metrics = {k: float(v) for k, v in data.items() if k.startswith("eval/")}
    return Result(Path(path), str(method), str(task), metrics)


def table_of(method: str, where: str = "") -> str:
    """The paper table that holds ``method`` (see :data:`TABLES`).

    Examples:
        >>> table_of("Map-RL (online)")
        'Table II: reinforcement learning'
    """
    for table, methods in TABLES.items():
        if method in methods:
            return table
    known = [m for ms in TABLES.values() for m in ms]
    raise EvalFileError(f"{where + ': ' if where else ''}unknown method {method!r}; known: {known}")
