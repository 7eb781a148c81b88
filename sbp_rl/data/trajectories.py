"""ManiSkill trajectory files (``.h5`` + ``.json``, as ``RecordEpisode`` writes them) as TensorDicts.

``mani_skill.utils.wrappers.RecordEpisode`` stores each episode as an HDF5 group ``traj_{episode_id}``
holding ``obs`` (``T + 1`` entries: the reset observation, then one per step; a nested group in
dict observation modes, one array in ``obs_mode="state"``), ``actions`` ``[T, A]``, ``terminated`` /
``truncated`` ``[T]``, ``success`` / ``fail`` ``[T]`` (when the task defines them), ``rewards``
``[T]`` and ``env_states``. The JSON file beside it holds ``env_info`` (env id, kwargs, episode
limit) and one entry per episode (``episode_id``, ``episode_seed``, ``reset_kwargs``,
``control_mode``, ``elapsed_steps``, ``success``, ...; sbp-rl's ``recipes/collect_demos`` adds
``scene_id``, ``split``, ``map_file`` and ``solved``).

:func:`read_trajectories` turns a file into one flat TensorDict of transitions with the observation
keys of :class:`sbp_rl.envs.ManiSkillEnv`; :func:`action_chunks` gives the ACT-style action-chunk
targets of every step.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

__all__ = ["action_chunks", "open_h5", "read_trajectories", "trajectory_paths"]

NestedKey = str | tuple[str, ...]

_OBS_GROUP = "obs"
_STATE_OBS_KEY = ("observation",)  # ManiSkillEnv's key for obs_mode="state"
_FLAG_KEYS = ("terminated", "truncated")
_INFO_KEYS = ("success", "fail")


def trajectory_paths(path: str | os.PathLike) -> tuple[Path, Path]:
    """The ``(.h5, .json)`` pair of a trajectory file, from either name or the name without suffix.

    Examples:
        >>> [p.name for p in trajectory_paths("demos/pick.h5")]
        ['pick.h5', 'pick.json']
        >>> [p.name for p in trajectory_paths("demos/pick")]
        ['pick.h5', 'pick.json']
    """
    path = Path(path)
    base = path.with_suffix("") if path.suffix in (".h5", ".json") else path
    return base.with_name(base.name + ".h5"), base.with_name(base.name + ".json")


def _as_key(key: NestedKey) -> tuple[str, ...]:
    if isinstance(key, str):
        return tuple(part for part in key.split("/") if part)
    if isinstance(key, tuple) and key and all(isinstance(k, str) for k in key):
        return key
    raise TypeError(f"obs_keys entries must be str ('agent/qpos') or tuples of str, got {key!r}")


def _obs_leaves(group: Any, prefix: tuple[str, ...] = ()) -> dict[tuple[str, ...], Any]:
    """Every dataset under an h5 ``obs`` group, by nested key."""
    import h5py

    out: dict[tuple[str, ...], Any] = {}
    for name, item in group.items():
        key = (*prefix, name)
        if isinstance(item, h5py.Group):
            out.update(_obs_leaves(item, key))
        else:
            out[key] = item
    return out


def _episode_obs(traj: Any) -> dict[tuple[str, ...], Any]:
    import h5py

    if _OBS_GROUP not in traj:
        return {}
    obs = traj[_OBS_GROUP]
    if isinstance(obs, h5py.Group):
        return _obs_leaves(obs)
    return {_STATE_OBS_KEY: obs}


def _select(
    available: Sequence[tuple[str, ...]], wanted: list[tuple[str, ...]] | None, where: str
) -> list[tuple[str, ...]]:
    if wanted is None:
        return list(available)
    chosen: list[tuple[str, ...]] = []
    for key in wanted:
        hits = [k for k in available if k[: len(key)] == key]
        if not hits:
            shown = ", ".join("/".join(k) for k in available) or "none"
            raise KeyError(
                f"obs key {'/'.join(key)!r} is not in {where}; its observations are: {shown}"
            )
        chosen += [k for k in hits if k not in chosen]
    return chosen


def open_h5(path: str | os.PathLike) -> Any:
    """``h5py.File(path, "r")``, or a ``ValueError`` naming the file when it is not a readable
    HDF5 file (truncated, corrupt, another format)."""
    import h5py

    try:
        return h5py.File(path, "r")
    except OSError as err:
        raise ValueError(
            f"{path} is not a readable HDF5 file (truncated or corrupt): {err}"
        ) from err


def _load_json(json_path: Path, h5_path: Path) -> dict:
    if not h5_path.is_file():
        raise FileNotFoundError(f"trajectory file {h5_path} does not exist")
    if not json_path.is_file():
        raise FileNotFoundError(
            f"trajectory metadata {json_path} does not exist (RecordEpisode writes it beside {h5_path.name})"
        )
    try:
        with open(json_path) as f:
            meta = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{json_path} is not valid JSON (truncated or corrupt): {err}") from err
    if not isinstance(meta, dict) or not isinstance(meta.get("episodes"), list):
        raise ValueError(f"{json_path} is not a ManiSkill trajectory JSON (no 'episodes' list)")
    for n, ep in enumerate(meta["episodes"]):
        if not isinstance(ep, dict) or not isinstance(ep.get("episode_id"), int):
            raise ValueError(f"{json_path}: episodes[{n}] has no integer 'episode_id'")
    return meta


def _column(traj: Any, name: str, length: int, where: str) -> np.ndarray | None:
    if name not in traj:
        return None
    data = np.asarray(traj[name][()])
    if data.shape[0] != length:
        raise ValueError(f"{where}: {name} has {data.shape[0]} entries, expected {length}")
    return data


def read_trajectories(
    path: str | os.PathLike,
    *,
    episodes: Sequence[int] | None = None,
    obs_keys: Sequence[NestedKey] | None = None,
    next_obs: bool = False,
) -> tuple[TensorDict, list[dict]]:
    """Read a ManiSkill trajectory file into one TensorDict of transitions, episode after episode.

    The result has batch size ``[N]``, ``N`` the total number of steps. Row ``i`` is one transition
    ``(o_t, a_t) -> o_{t+1}``:

    - the observation ``o_t`` under ManiSkillEnv's nested keys, with ManiSkill's dtypes:
      ``("agent", "qpos")``, ``("extra", ...)``, ``("sensor_data", CAM, "rgb")`` (uint8 ``[H, W, 3]``),
      ``("sensor_data", CAM, "depth")`` (int16 mm ``[H, W, 1]``), ``("sensor_data", CAM, "segmentation")``
      (int16), ``("sensor_param", CAM, "intrinsic_cv" | "extrinsic_cv" | "cam2world_gl")``; a file of
      ``obs_mode="state"`` gives ``"observation"``;
    - ``"action"`` ``[A]`` (float32), ``"episode"`` (int64, the index of the episode's entry in the
      returned metadata list) and ``"step"`` (int64 ``t``, 0 at the reset observation);
    - ``"done"``, ``"terminated"``, ``"truncated"`` ``[1]`` (all False: ``o_t`` is never terminal) and
      ``("next", "done" | "terminated" | "truncated")`` ``[1]`` bool, ``("next", "reward")`` ``[1]``
      (when recorded), ``("next", "success" | "fail")`` ``[]`` bool (when the task defines them);
    - with ``next_obs=True`` also ``o_{t+1}`` under ``("next", <obs key>)``.

    Args:
        path (str or PathLike): the ``.h5`` file (or the same name with ``.json`` or no suffix); the
            ``.json`` metadata must sit beside it.

    Keyword Args:
        episodes (sequence of int, optional): the ``episode_id`` values to read, in this order.
            Defaults to every episode of the file, in file order.
        obs_keys (sequence of str or tuple, optional): the observation entries to read, as nested keys
            (``("agent", "qpos")``) or ``/`` paths (``"sensor_data/base_camera/rgb"``); a prefix such
            as ``"agent"`` reads everything under it. Defaults to every entry.
        next_obs (bool, optional): also read the next observation of every step. Defaults to ``False``.

    Returns:
        (TensorDict, list[dict]): the transitions, and each read episode's JSON entry (``episode_id``,
        ``episode_seed``, ``reset_kwargs``, ``control_mode``, ``elapsed_steps``, ``success``, and the
        ``scene_id`` / ``split`` / ``map_file`` / ``solved`` fields of ``recipes/collect_demos``)
        in ``"episode"`` order.

    Raises:
        FileNotFoundError: the ``.h5`` or the ``.json`` file is missing.
        KeyError: an entry of ``obs_keys`` or ``episodes`` is not in the file (the message lists what is).
        ValueError: the file's arrays do not have the ``T + 1`` / ``T`` lengths ManiSkill writes.

    Examples:
        >>> import tempfile, h5py, json, numpy as np
        >>> folder = Path(tempfile.mkdtemp())
        >>> with h5py.File(folder / "demo.h5", "w") as f:
        ...     g = f.create_group("traj_0")
        ...     g["obs/agent/qpos"] = np.zeros((4, 9), np.float32)
        ...     g["actions"] = np.ones((3, 8), np.float32)
        ...     g["terminated"] = np.array([False, False, True])
        ...     g["truncated"] = np.zeros(3, bool)
        ...     g["success"] = np.array([False, False, True])
        >>> _ = (folder / "demo.json").write_text(json.dumps(
        ...     {"episodes": [{"episode_id": 0, "elapsed_steps": 3, "scene_id": 7}]}))
        >>> td, meta = read_trajectories(folder / "demo.h5")
        >>> td.batch_size, td["agent", "qpos"].shape, td["step"].tolist()
        (torch.Size([3]), torch.Size([3, 9]), [0, 1, 2])
        >>> td["next", "done"].squeeze(-1).tolist(), meta[0]["scene_id"]
        ([False, False, True], 7)
        >>> read_trajectories(folder / "demo.h5", obs_keys=["extra/tcp_pose"])
        Traceback (most recent call last):
        ...
        KeyError: "obs key 'extra/tcp_pose' is not in ...demo.h5 (traj_0); its observations are: agent/qpos"
    """

    h5_path, json_path = trajectory_paths(path)
    meta = _load_json(json_path, h5_path)
    by_id = {int(ep["episode_id"]): ep for ep in meta["episodes"]}
    if len(by_id) < len(meta["episodes"]):
        seen = [int(ep["episode_id"]) for ep in meta["episodes"]]
        twice = sorted({i for i in seen if seen.count(i) > 1})
        raise ValueError(f"{json_path} lists episode ids {twice} more than once")
    ids = list(by_id) if episodes is None else [int(e) for e in episodes]
    wanted = None if obs_keys is None else [_as_key(k) for k in obs_keys]

    entries: list[dict] = []
    with open_h5(h5_path) as f:
        trajs = []
        for ep_id in ids:
            name = f"traj_{ep_id}"
            if ep_id not in by_id:
                raise KeyError(
                    f"episode {ep_id} is not in {json_path} (its episode ids: {sorted(by_id)})"
                )
            if name not in f:
                held = sorted(int(k[5:]) for k in f if k.startswith("traj_") and k[5:].isdigit())
                raise KeyError(f"episode {ep_id} is not in {h5_path} (its episode ids: {held})")
            trajs.append((f[name], f"{h5_path} ({name})"))
            entries.append(by_id[ep_id])
        if not trajs:
            return TensorDict({}, batch_size=[0]), entries
        columns = [_read_columns(traj, index, where) for index, (traj, where) in enumerate(trajs)]
        for (_, where), c in zip(trajs, columns, strict=True):
            if c.keys() != columns[0].keys():
                odd = sorted("/".join(k) for k in c.keys() ^ columns[0].keys())
                raise ValueError(f"{where} differs from the first episode read in {odd}")
        data = {k: torch.cat([c[k] for c in columns]) for k in columns[0]}
        data.update(_read_obs(trajs, [len(c[("step",)]) for c in columns], wanted, next_obs))
    return TensorDict(_nest(data), batch_size=[len(data[("step",)])]), entries


def _read_obs(
    trajs: list[tuple[Any, str]],
    lengths: list[int],
    wanted: list[tuple[str, ...]] | None,
    next_obs: bool,
) -> dict[tuple[str, ...], torch.Tensor]:
    """The observations of every episode, read straight into one array per key (no second copy)."""
    first, where = trajs[0]
    leaves = _episode_obs(first)
    keys = _select(sorted(leaves), wanted, where)
    total = sum(lengths)
    out: dict[tuple[str, ...], np.ndarray] = {}
    for key in keys:
        shape, dtype = leaves[key].shape[1:], leaves[key].dtype
        out[key] = np.empty((total, *shape), dtype=dtype)
        if next_obs:
            out[("next", *key)] = np.empty((total, *shape), dtype=dtype)
    offset = 0
    for (traj, where), steps in zip(trajs, lengths, strict=True):
        leaves = _episode_obs(traj)
        for key in keys:
            name = "obs/" + "/".join(key)
            if key not in leaves:
                raise KeyError(f"{where} has no {name} (the first episode read has it)")
            ds = leaves[key]
            if ds.shape[0] != steps + 1:
                raise ValueError(
                    f"{where}: {name} has {ds.shape[0]} entries; ManiSkill writes "
                    f"T + 1 = {steps + 1} observations for {steps} actions"
                )
            if ds.shape[1:] != out[key].shape[1:] or ds.dtype != out[key].dtype:
                raise ValueError(
                    f"{where}: {name} is {ds.dtype} {ds.shape[1:]}, the first episode read has "
                    f"{out[key].dtype} {out[key].shape[1:]}"
                )
            rows = np.s_[offset : offset + steps]
            if steps:
                ds.read_direct(out[key], np.s_[:steps], rows)
                if next_obs:
                    ds.read_direct(out[("next", *key)], np.s_[1 : steps + 1], rows)
        offset += steps
    return {k: torch.from_numpy(v) for k, v in out.items()}


def _read_columns(traj: Any, index: int, where: str) -> dict[tuple[str, ...], torch.Tensor]:
    """Everything of one episode but its observations: actions, indices, done flags, reward, success."""
    if "actions" not in traj:
        raise ValueError(f"{where} has no 'actions' dataset")
    actions = np.asarray(traj["actions"][()])
    if np.issubdtype(actions.dtype, np.floating) and not np.isfinite(actions).all():
        bad = np.flatnonzero(~np.isfinite(actions.reshape(len(actions), -1)).all(-1))
        raise ValueError(f"{where}: actions of steps {bad[:10].tolist()} hold NaN or inf")
    steps = actions.shape[0]
    out: dict[tuple[str, ...], torch.Tensor] = {}
    out[("action",)] = torch.from_numpy(actions.astype(np.float32, copy=False))
    out[("episode",)] = torch.full((steps,), index, dtype=torch.int64)
    out[("step",)] = torch.arange(steps, dtype=torch.int64)
    false = torch.zeros(steps, 1, dtype=torch.bool)
    flags = {}
    for name in _FLAG_KEYS:
        column = _column(traj, name, steps, where)
        flags[name] = false if column is None else torch.from_numpy(column.astype(bool)).view(-1, 1)
        out[(name,)] = false
        out[("next", name)] = flags[name]
    out[("done",)] = false
    out[("next", "done")] = flags["terminated"] | flags["truncated"]
    rewards = _column(traj, "rewards", steps, where)
    if rewards is not None:
        out[("next", "reward")] = torch.from_numpy(rewards.astype(np.float32)).view(-1, 1)
    for name in _INFO_KEYS:
        column = _column(traj, name, steps, where)
        if column is not None:
            out[("next", name)] = torch.from_numpy(column.astype(bool))
    return out


def _nest(flat: dict[tuple[str, ...], torch.Tensor]) -> dict:
    root: dict = {}
    for key, value in flat.items():
        node = root
        for part in key[:-1]:
            node = node.setdefault(part, {})
        node[key[-1]] = value
    return root


def action_chunks(
    td: TensorDictBase,
    chunk_size: int,
    *,
    action_key: NestedKey = "action",
    episode_key: NestedKey = "episode",
    step_key: NestedKey = "step",
) -> tuple[torch.Tensor, torch.Tensor]:
    """The next ``chunk_size`` actions of every step, within its own episode (ACT's training targets).

    Row ``i`` of the result holds the actions of steps ``t, t + 1, ..., t + H - 1`` of row ``i``'s
    episode. Past the episode's last step the chunk repeats the episode's last action and ``is_pad``
    is True there (mask those entries out of the loss). An episode is a run of consecutive rows with
    the same ``episode_key`` whose ``step_key`` rises by one per row, as :func:`read_trajectories`
    writes them; a chunk never crosses into another episode (or a gap in the steps).

    Args:
        td (TensorDictBase): transitions with batch size ``[N]``, in time order within each episode.
        chunk_size (int): ``H``, actions per chunk (>= 1).

    Keyword Args:
        action_key (NestedKey, optional): the ``[N, A]`` actions. Defaults to ``"action"``.
        episode_key (NestedKey, optional): the ``[N]`` episode index. Defaults to ``"episode"``.
        step_key (NestedKey, optional): the ``[N]`` step index. Defaults to ``"step"``.

    Returns:
        (torch.Tensor, torch.Tensor): ``chunks`` ``[N, H, A]`` and ``is_pad`` ``[N, H]`` (bool).

    Examples:
        >>> td = TensorDict(
        ...     {"action": torch.arange(5.0).unsqueeze(-1),
        ...      "episode": torch.tensor([0, 0, 0, 1, 1]), "step": torch.tensor([0, 1, 2, 0, 1])},
        ...     batch_size=[5],
        ... )
        >>> chunks, is_pad = action_chunks(td, 3)
        >>> chunks.squeeze(-1).tolist()
        [[0.0, 1.0, 2.0], [1.0, 2.0, 2.0], [2.0, 2.0, 2.0], [3.0, 4.0, 4.0], [4.0, 4.0, 4.0]]
        >>> is_pad.int().tolist()
        [[0, 0, 0], [0, 0, 1], [0, 1, 1], [0, 0, 1], [0, 1, 1]]
    """
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")
    if td.batch_dims != 1:
        raise ValueError(
            f"td must have one batch dimension [N] (flat transitions), got batch size {td.batch_size}"
        )
    actions = td.get(action_key)
    episode = td.get(episode_key).reshape(-1)
    step = td.get(step_key).reshape(-1)
    n = actions.shape[0]
    if n == 0:
        return actions.new_zeros((0, chunk_size, *actions.shape[1:])), torch.zeros(
            0, chunk_size, dtype=torch.bool, device=actions.device
        )
    # Row i continues row i - 1 when both are the same episode and the step rises by one.
    breaks = torch.ones(n, dtype=torch.bool, device=actions.device)
    breaks[1:] = (episode[1:] != episode[:-1]) | (step[1:] != step[:-1] + 1)
    run = torch.cumsum(breaks.long(), 0) - 1
    run_end = torch.zeros(int(run[-1]) + 1, dtype=torch.long, device=actions.device)
    run_end.scatter_reduce_(0, run, torch.arange(n, device=actions.device), reduce="amax")
    last = run_end[run]  # [N] index of the last row of each row's episode
    wanted = torch.arange(n, device=actions.device).unsqueeze(1) + torch.arange(
        chunk_size, device=actions.device
    )
    is_pad = wanted > last.unsqueeze(1)
    index = torch.minimum(wanted, last.unsqueeze(1))
    return actions[index], is_pad
