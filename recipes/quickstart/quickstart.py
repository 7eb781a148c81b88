"""The main job and the RL study: maps, PPO with and without the map, evaluation, tables and curves.

One pipeline, two configs: ``config.yaml`` is the main job (one seed, No map against Map-RL
with offline maps, about 11 minutes on 2 CPU cores) and ``rl_study.yaml`` the whole study
(every method, three seeds). Each stage is a recipe run in a subprocess with Hydra overrides,
all under this run's folder:

1. ``maps_train`` / ``maps_ood``: recipes/build_maps on the training scenes (decoder
   pre-training, then the other scenes with it frozen) and on the OOD scenes;
2. per seed ``s`` (``seed_<s>/``), each a recipes/ppo run ending with an ID / OOD evaluation:

   - ``stage1``: stage 1 (proprioception and task id, zero map token), ``ppo.stage1_frames``;
   - ``map_offline``: Map-RL, stage 2 from that checkpoint over the offline maps,
     ``ppo.stage2_frames`` more;
   - ``no_map``: the same stage-1 run continued for those frames (the map-less policy at the
     same budget);
   - ``map_online``: the Map-RL policy evaluated with online mapping (Algorithm 1);
   - ``displaced_offline`` / ``displaced_online``: both evaluated with the objects moved
     away from where the offline maps show them (``displacement``);
   - ``image_rl``: stage 1 reading the wrist camera's image every step, for
     ``image_rl.frames`` frames;

3. ``privileged``: stage 1 with the object poses and the TCP-to-goal vector in the state, the
   whole budget (one seed);
4. the report: ``results.json``, ``tables.md`` (mean and 95 % confidence interval per cell) and
   ``curves.png`` (SR and ER against frames), in the run dir and in ``report_dir``.

``methods`` picks the stages. A finished stage leaves a marker with the key of its command (and
of the stages it depends on); a rerun skips the stages whose key still matches, resumes an
interrupted PPO stage from its newest checkpoint, and redoes a stage whose settings changed.

    python recipes/quickstart/quickstart.py                       # the main job
    python recipes/quickstart/quickstart.py --config-name rl_study  # the study (docs/results/rl)
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import hydra
from omegaconf import DictConfig, OmegaConf

from sbp_rl.mapping.map_set import MAP_FILE, MapSet
from sbp_rl.train.schemas import register_schemas

register_schemas()  # the config's types: defaults: [quickstart_schema] in config.yaml

RECIPES = Path(__file__).resolve().parents[1]  # recipes/ (in a wheel: sbp_rl/recipes)
ROOT = RECIPES.parent  # the checkout (its git commit goes into results.json)
MARKER = ".quickstart_stage.json"
METHODS = (
    "privileged",
    "no_map",
    "map_offline",
    "map_online",
    "displaced",
    "image_rl",
)
"""What ``methods`` may hold (``map_online`` and ``displaced`` need ``map_offline``)."""
NAMES = {
    "privileged": "Privileged state",
    "no_map": "No map",
    "map_offline": "Map-RL (offline)",
    "map_online": "Map-RL (online)",
    "displaced_offline": "Map-RL (offline), objects displaced",
    "displaced_online": "Map-RL (online), objects displaced",
    "image_rl": "Image-RL",
    "random": "Random policy",
}
"""Row names of the report, by run (what each policy observes)."""
PAPER_TABLE_II = {"Map-RL (offline)": (0.94, 0.95), "Map-RL (online)": (0.97, 1.00)}
"""SR (ID, OOD) of the paper's Table II (its own tasks and budget), for reference."""


class StageError(RuntimeError):
    """A stage of the job failed; the message names the stage, its log and its last lines."""


@dataclass(frozen=True)
class Stage:
    """One step of the job: a subprocess command, the folder it owns and the files it must leave.

    Attributes:
        name (str): short name (``maps_train``, ``seed_0/stage1`` ...), used in messages.
        what (str): one line saying what it does.
        command (tuple[str, ...]): the command line (interpreter first).
        run_dir (Path): the folder the stage writes (its Hydra run dir).
        outputs (tuple[Path, ...]): files that must exist once the stage has finished.
        resumable (bool): an interrupted run continues in its folder instead of starting afresh.
        after (tuple[str, ...]): names of the stages it reads the outputs of.
        seed_checkpoint (Path | None): a checkpoint folder whose newest file is copied into
            ``run_dir/checkpoints`` before a fresh start (a run that continues another).
        frames (int | None): the frames a PPO training stage collects in all (its progress is
            read from its CSV logs); ``None``: its log's last line shows the progress.
    """

    name: str
    what: str
    command: tuple[str, ...]
    run_dir: Path
    outputs: tuple[Path, ...]
    resumable: bool = False
    after: tuple[str, ...] = ()
    seed_checkpoint: Path | None = None
    frames: int | None = None

    def key(self, upstream: str = "") -> str:
        """Digest of the command (interpreter and what leaves results alone, such as videos,
        left out) and of the stages it depends on."""
        kept = [a for a in self.command[1:] if not a.startswith(UNKEYED)]
        text = json.dumps([upstream, *kept])
        return hashlib.sha256(text.encode()).hexdigest()[:16]


UNKEYED = ("eval.video=", "eval.video_episodes=")
"""Overrides that change no result: a finished stage is kept when only they differ."""


def override(key: str, value: Any) -> str:
    """A Hydra ``key=value`` override; lists become ``[a,b]``, strings with special characters are quoted.

    Examples:
        >>> override("scenes.pretrain_ids", [0, 1]), override("env.split", "train")
        ('scenes.pretrain_ids=[0,1]', 'env.split=train')
        >>> override("mapping.map_file", "{split}_{scene_id:03d}.pt")
        "mapping.map_file='{split}_{scene_id:03d}.pt'"
        >>> override("model.map_token.centroid_lattice", {"spacing": 0.02, "heights": [0.06]})
        'model.map_token.centroid_lattice={spacing:0.02,heights:[0.06]}'
    """
    return f"{key}={_value(value)}"


def _value(value: Any) -> str:
    if isinstance(value, list | tuple):
        return "[" + ",".join(_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ",".join(f"{k}:{_value(v)}" for k, v in value.items()) + "}"
    if isinstance(value, bool):
        return str(value).lower()
    if value is None:
        return "null"
    text = str(value)
    if isinstance(value, str | Path) and any(c in text for c in " {}:=,[]()'\"\\*?"):
        return "'" + text.replace("\\", "\\\\").replace("'", "\\'") + "'"
    return text


def _plain(node: Any) -> Any:
    return OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else node


def recipe(name: str) -> str:
    """Path of ``recipes/<name>/<name>.py``."""
    return str(RECIPES / name / f"{name}.py")


def check_methods(cfg: DictConfig) -> list[str]:
    """The configured ``methods``, checked: known names, and what each needs."""
    methods = list(cfg.methods)
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"methods: unknown {unknown}; known: {list(METHODS)}")
    for needs_map in ("map_online", "displaced"):
        if needs_map in methods and "map_offline" not in methods:
            raise ValueError(
                f"methods: {needs_map} evaluates the map_offline policy: add map_offline"
            )
    if not cfg.seeds:
        raise ValueError("seeds: give at least one PPO seed")
    return methods


# --------------------------------------------------------------------------------------------- #
# The stages
# --------------------------------------------------------------------------------------------- #
def scene_ids(cfg: DictConfig) -> dict[str, list[int]]:
    """Split -> the scenes the policy meets: ``scene_id`` of each split, or (``scene_id: null``)
    every scene of the task's train and ood splits."""
    if cfg.scene_id is not None:
        return {"train": [int(cfg.scene_id)], "ood": [int(cfg.scene_id)]}
    from sbp_rl.envs.registry import task_splits

    splits = task_splits(cfg.task)
    if splits is None or not {"train", "ood"} <= set(splits):
        raise ValueError(
            f"scene_id=null (every scene) needs a task with train and ood scenes, not {cfg.task}"
        )
    return {split: list(splits[split]) for split in ("train", "ood")}


def map_stages(cfg: DictConfig, out: Path, python: str) -> list[Stage]:
    """build_maps on the training scenes (with the decoder), then on the OOD scenes (decoder frozen)."""
    m = cfg.maps
    scenes = scene_ids(cfg)
    missing = [i for i in scenes["train"] if i not in m.pretrain_ids]
    if cfg.scene_id is not None and missing:
        raise ValueError(
            f"maps.pretrain_ids={list(m.pretrain_ids)} must hold scene_id={cfg.scene_id} (the "
            "training scene needs a map)"
        )
    common = [
        override("seed", cfg.seed),
        override("env.task", cfg.task),
        override("env.image_size", m.image_size),
        override("scan.num_views", m.num_views),
        override("scan.held_out_views", m.held_out_views),
        *(override(f"grid.{k}", _plain(v)) for k, v in m.grid.items()),
        override("grid.hashed", False),
        override("decoder.hidden_dim", m.decoder.hidden_dim),
        override("decoder.num_layers", m.decoder.num_layers),
        override("output.maps_dir", out / "maps"),
        *m.overrides,
    ]
    train_dir, ood_dir = out / "build_maps_train", out / "build_maps_ood"
    decoder = train_dir / "decoder.pt"
    train = Stage(
        "maps_train",
        f"offline maps of {len(m.pretrain_ids) + len(missing)} training scenes and the shared decoder",
        (
            python,
            recipe("build_maps"),
            override("hydra.run.dir", train_dir),
            override("env.split", "train"),
            override("scenes.pretrain_ids", list(m.pretrain_ids)),
            override("scenes.new_ids", missing),
            override("fit.pretrain_steps", m.pretrain_steps),
            override("fit.new_steps", m.new_steps),
            *common,
        ),
        train_dir,
        (decoder, train_dir / "summary.json"),
    )
    ood = Stage(
        "maps_ood",
        f"offline maps of {len(scenes['ood'])} OOD scene(s) with the decoder frozen",
        (
            python,
            recipe("build_maps"),
            override("hydra.run.dir", ood_dir),
            override("env.split", "ood"),
            override("scenes.pretrain_ids", []),
            override("scenes.new_ids", scenes["ood"]),
            override("decoder.load", decoder),
            override("fit.new_steps", m.new_steps),
            *common,
        ),
        ood_dir,
        (ood_dir / "summary.json",),
        after=("maps_train",),
    )
    return [train, ood]


def map_file_pattern(maps_dir: Path, scenes: dict[str, Sequence[int]]) -> str:
    """The ``mapping.map_file`` pattern of build_maps' files, once every map of ``scenes`` (split -> ids)
    is there."""
    maps = MapSet(maps_dir)
    missing = [
        str(path)
        for split, ids in scenes.items()
        for path in maps.paths(split, ids).values()
        if not path.is_file()
    ]
    if missing:
        raise StageError(
            f"maps: missing map files {missing[:5]}{' ...' if len(missing) > 5 else ''}"
        )
    return MAP_FILE


def _ppo_common(cfg: DictConfig, out: Path, seed: int) -> list[str]:
    """The overrides every PPO run of the job shares (task, observation, PPO, evaluation)."""
    p, e = cfg.ppo, cfg.eval
    grid = [override(f"mapping.grid.{k}", _plain(v)) for k, v in cfg.maps.grid.items()]
    return [
        override("seed", seed),
        override("env.env_id", cfg.task),
        override("env.obs_mode", "state_dict"),
        override("env.control_mode", p.control_mode),
        override("env.split", "train"),
        *([override("+env.kwargs.scene_id", cfg.scene_id)] if cfg.scene_id is not None else []),
        override("env.max_episode_steps", p.max_episode_steps),
        override("model.state_keys", list(p.state_keys)),
        override("model.task_embedding.dim", p.task_embedding_dim),
        override("model.hidden_dim", p.hidden_dim),
        override("model.num_layers", p.num_layers),
        override("model.init_scale", p.init_scale),
        override("model.normalize_state", p.normalize_state),
        override("model.map_token.dim", p.map_token.dim),
        override("model.map_token.num_heads", p.map_token.num_heads),
        override("model.map_token.gate_bias", p.map_token.gate_bias),
        override("model.map_token.normalize", p.map_token.normalize),
        override("model.map_token.centroids", p.map_token.centroids),
        override("model.map_token.centroid_scale", p.map_token.centroid_scale),
        override("model.map_token.queries", list(p.map_token.queries)),
        override("model.map_token.learn_queries", p.map_token.learn_queries),
        override("model.map_token.centroid_lattice", _plain(p.map_token.centroid_lattice)),
        override("model.map_token.centroid_origin", p.map_token.centroid_origin),
        override("model.map_token.centroid_first", p.map_token.centroid_first),
        override("model.map_token.pointnet.hidden_dims", list(p.map_token.pointnet_hidden)),
        override("model.map_token.pointnet.out_dim", p.map_token.pointnet_out),
        override("optim.lr", p.lr),
        override("loss.gamma", p.gamma),
        override("loss.ppo_epochs", p.ppo_epochs),
        override("loss.mini_batch_size", p.mini_batch_size),
        override("collector.backend", "multi"),
        override("collector.num_workers", p.num_workers),
        override("collector.frames_per_batch", p.frames_per_batch),
        override("eval.seeds", list(e.seeds)),
        override("eval.episodes_per_seed", e.episodes_per_seed),
        override("eval.interval_frames", e.interval_frames),
        override("eval.random_baseline", e.random_baseline),
        override("eval.ood_split", "ood"),
        override("logger.progress_bar", False),
        override("checkpoint.resume", True),
        override("mapping.map_dir", out / "maps"),
        override("mapping.map_file", MAP_FILE),
        override("mapping.decoder.path", out / "build_maps_train" / "decoder.pt"),
        *grid,
    ]


def _ppo(
    name: str,
    what: str,
    run_dir: Path,
    args: Sequence[str],
    python: str,
    after: Sequence[str] = (),
    seed_checkpoint: Path | None = None,
) -> Stage:
    """A recipes/ppo stage; every one reads the maps (and the decoder), so it follows them."""
    trains = not any(a.startswith("eval.checkpoint=") for a in args)
    totals = [int(a.split("=", 1)[1]) for a in args if a.startswith("collector.total_frames=")]
    return Stage(
        name,
        what,
        (python, recipe("ppo"), override("hydra.run.dir", run_dir), *args),
        run_dir,
        (run_dir / "eval.json",),
        resumable=True,
        after=("maps_ood", *after),
        seed_checkpoint=seed_checkpoint,
        frames=totals[-1] if trains and totals else None,
    )


def ppo_stages(cfg: DictConfig, out: Path, python: str) -> list[Stage]:
    """The PPO runs and evaluations of ``methods``, per seed (see the module docstring)."""
    methods = check_methods(cfg)
    p = cfg.ppo
    n1, n2 = p.stage1_frames, p.stage2_frames
    stages: list[Stage] = []
    if "privileged" in methods:
        run_dir = out / "privileged"
        args = [
            *_ppo_common(cfg, out, cfg.seeds[0]),
            override("model.state_keys", [*p.state_keys, *p.privileged_keys]),
            override("curriculum.stage", 1),
            override("collector.total_frames", n1 + n2),
            *p.overrides,
        ]
        what = f"Privileged state (object poses and TCP-to-goal vector), {n1 + n2} frames"
        stages.append(_ppo("privileged", what, run_dir, args, python))
    for seed in cfg.seeds:
        seed_dir = out / f"seed_{seed}"
        common = _ppo_common(cfg, out, seed)
        s1 = seed_dir / "stage1"
        stage1 = f"seed_{seed}/stage1"
        needs_stage1 = {"no_map", "map_offline"} & set(methods)
        if needs_stage1:
            args = [
                *common,
                override("curriculum.stage", 1),
                override("collector.total_frames", n1),
                *p.overrides,
            ]
            what = f"stage 1 (proprioception and task id), {n1} frames"
            stages.append(_ppo(stage1, what, s1, args, python))
        if "map_offline" in methods:
            args = [
                *common,
                override("curriculum.stage", 2),
                override("curriculum.init_from", s1 / "checkpoints"),
                override("mapping.mode", "offline"),
                override("collector.total_frames", n2),
                override("eval.video", cfg.eval.video),
                *p.overrides,
            ]
            what = f"Map-RL (offline maps), stage 2 from stage 1, {n2} frames"
            stages.append(
                _ppo(
                    f"seed_{seed}/map_offline",
                    what,
                    seed_dir / "map_offline",
                    args,
                    python,
                    after=(stage1,),
                )
            )
        if "no_map" in methods:
            args = [
                *common,
                override("curriculum.stage", 1),
                override("collector.total_frames", n1 + n2),
                *p.overrides,
            ]
            what = f"No map: stage 1 continued to {n1 + n2} frames"
            stages.append(
                _ppo(
                    f"seed_{seed}/no_map",
                    what,
                    seed_dir / "no_map",
                    args,
                    python,
                    after=(stage1,),
                    seed_checkpoint=s1 / "checkpoints",
                )
            )
        checkpoint = seed_dir / "map_offline" / "checkpoints"
        evals = []
        if "map_online" in methods:
            evals.append(("map_online", "online", []))
        if "displaced" in methods:
            moved = override("+env.kwargs.displacement", list(cfg.displacement))
            evals += [
                ("displaced_offline", "offline", [moved]),
                ("displaced_online", "online", [moved]),
            ]
        for name, mode, extra in evals:
            run_dir = seed_dir / name
            online = (
                [override("mapping.clear_free_space", cfg.online.clear_free_space)]
                if mode == "online"
                else []
            )
            args = [
                override("eval.checkpoint", checkpoint),
                override("mapping.mode", mode),
                *online,
                *extra,
                override("eval.seeds", list(cfg.eval.seeds)),
                override("eval.episodes_per_seed", cfg.eval.episodes_per_seed),
                override("logger.progress_bar", False),
            ]
            what = f"{NAMES[name]}: the Map-RL policy evaluated"
            stages.append(
                _ppo(
                    f"seed_{seed}/{name}",
                    what,
                    run_dir,
                    args,
                    python,
                    after=(f"seed_{seed}/map_offline",),
                )
            )
        if "image_rl" in methods and seed in cfg.image_rl.seeds:
            i = cfg.image_rl
            args = [
                *common,
                override("env.obs_mode", "rgb"),
                override("env.camera_size", i.camera_size),
                override("model.use_image", True),
                override("curriculum.stage", 1),
                override("collector.total_frames", i.frames),
                override("eval.interval_frames", i.eval_interval_frames),
                *p.overrides,
            ]
            what = f"Image-RL (the wrist camera every step), {i.frames} frames"
            stages.append(_ppo(f"seed_{seed}/image_rl", what, seed_dir / "image_rl", args, python))
    return stages


# --------------------------------------------------------------------------------------------- #
# Running a stage
# --------------------------------------------------------------------------------------------- #
def read_marker(stage: Stage) -> dict[str, Any] | None:
    """The stage's marker (``{"key", "done", "seconds"}``), or ``None``."""
    path = stage.run_dir / MARKER
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def is_done(stage: Stage, key: str) -> bool:
    """The stage finished with this key and its outputs are all there."""
    marker = read_marker(stage)
    return bool(
        marker and marker.get("key") == key and marker.get("done") and _outputs_exist(stage)
    )


def _outputs_exist(stage: Stage) -> bool:
    return all(p.is_file() for p in stage.outputs)


def _write_marker(stage: Stage, key: str, done: bool, seconds: float | None = None) -> None:
    from sbp_rl._io import atomic_write

    text = json.dumps({"key": key, "done": done, "seconds": seconds, "command": stage.command})
    atomic_write(stage.run_dir / MARKER, lambda tmp: Path(tmp).write_text(text))


def _copy_newest_checkpoint(source: Path, run_dir: Path) -> None:
    from sbp_rl.checkpoint import latest_checkpoint

    newest = latest_checkpoint(source)
    if newest is None:
        raise StageError(f"no checkpoint in {source} to continue from")
    target = run_dir / "checkpoints"
    target.mkdir(parents=True, exist_ok=True)
    shutil.copy2(newest, target / newest.name)


def _die_with_parent() -> None:
    """In the child, before its command: SIGTERM when the job dies, even by ``kill -9`` (Linux)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass  # not Linux: an interrupted job still ends its stage (see _run_owned)


def _run_owned(
    command: list[str], out: Any, cwd: Path | None, progress: Callable[[], None] | None = None
) -> int:
    """Run ``command`` in its own process group and wait, calling ``progress`` every second or
    two; if this job is interrupted (Ctrl-C, SIGTERM) or killed, the whole group (the recipe and
    its collector workers) is ended too, so that no orphan keeps writing a stage that a rerun
    resumes."""
    proc = subprocess.Popen(
        command,
        stdout=out,
        stderr=subprocess.STDOUT,
        cwd=cwd,
        start_new_session=True,
        preexec_fn=_die_with_parent,
    )
    try:
        while True:
            try:
                return proc.wait(timeout=1.5)
            except subprocess.TimeoutExpired:
                if progress is not None:
                    try:
                        progress()
                    except (
                        Exception
                    ):  # a half-written log line: showing progress never ends a stage
                        pass
    except BaseException:
        _end_group(proc)
        raise


class StageProgress:
    """What a running stage has done, shown while it runs: its collected frames out of all
    (from its CSV logs' ``time/fps`` steps) for a PPO training stage, its log's last line
    otherwise. On a terminal a tqdm bar; in a log file a plain line every ``interval`` seconds."""

    def __init__(self, stage: Stage, log: Path, interval: float = 60.0) -> None:
        import tqdm

        self.stage, self.log, self.interval = stage, log, interval
        self.start = self.last = time.perf_counter()
        self.bar = None
        if sys.stderr.isatty():  # tqdm's stream
            self.bar = tqdm.tqdm(
                total=stage.frames, desc=f"    {stage.name}", unit=" frames", leave=False
            )

    def frames(self) -> int:
        from sbp_rl.curves import read_scalar

        rows = read_scalar(self.stage.run_dir, "time/fps")
        return rows[-1][0] if rows else 0

    def last_line(self) -> str:
        try:
            with open(self.log, "rb") as f:
                f.seek(max(0, f.seek(0, os.SEEK_END) - 4096))
                tail = f.read().decode(errors="replace")
        except OSError:
            return ""
        lines = [ln.strip() for ln in tail.replace("\r", "\n").splitlines() if ln.strip()]
        return lines[-1][-90:] if lines else ""

    def __call__(self) -> None:
        now = time.perf_counter()
        if self.bar is not None:
            if self.stage.frames:
                self.bar.update(max(0, self.frames() - self.bar.n))
            else:
                self.bar.set_postfix_str(self.last_line()[-60:], refresh=True)
            return
        if now - self.last < self.interval:
            return
        self.last = now
        done = (
            f"{self.frames()} / {self.stage.frames} frames"
            if self.stage.frames
            else self.last_line()
        )
        print(f"    {self.stage.name}, {now - self.start:.0f} s: {done}", flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _end_group(proc: subprocess.Popen, grace: float = 20.0) -> None:
    """SIGTERM to ``proc``'s process group, then SIGKILL after ``grace`` seconds."""
    for sig, wait in ((signal.SIGTERM, grace), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            continue


def run_stage(stage: Stage, key: str, log: Path, cwd: Path | None = None) -> float:
    """Run ``stage`` unless it is done with ``key``; return its seconds (0.0 when skipped).

    Output from earlier settings (a marker with another key) is removed first; an interrupted
    resumable stage with the same key continues in its folder. A failure raises
    :class:`StageError` naming the stage, the log and its last lines.
    """
    if is_done(stage, key):
        return 0.0
    marker = read_marker(stage)
    if marker is not None and (marker.get("key") != key or not stage.resumable):
        shutil.rmtree(stage.run_dir)
        marker = None
    stage.run_dir.mkdir(parents=True, exist_ok=True)
    if marker is None and stage.seed_checkpoint is not None:
        _copy_newest_checkpoint(stage.seed_checkpoint, stage.run_dir)
    _write_marker(stage, key, done=False)
    start = time.perf_counter()
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f:  # a resumed stage keeps the output of its interrupted run
        f.write(f"==== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(stage.command)}\n")
        f.flush()
        progress = StageProgress(stage, log)
        try:
            returncode = _run_owned(list(stage.command), f, cwd, progress)
        finally:
            progress.close()
    seconds = time.perf_counter() - start
    missing = [str(p) for p in stage.outputs if not p.is_file()]
    if returncode != 0 or missing:
        tail = "\n".join(log.read_text(errors="replace").splitlines()[-20:])
        why = f"exit code {returncode}" if returncode else f"missing outputs {missing}"
        raise StageError(f"stage {stage.name} failed ({why}); log: {log}\n{tail}")
    _write_marker(stage, key, done=True, seconds=seconds)
    return seconds


# --------------------------------------------------------------------------------------------- #
# The report
# --------------------------------------------------------------------------------------------- #
T_95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}
"""Two-sided 95 % quantiles of Student's t by degrees of freedom (n - 1)."""


def mean_ci(values: Sequence[float]) -> tuple[float, float]:
    """Mean and half-width of its 95 % confidence interval (Student's t; 0 for one value).

    Examples:
        >>> m, h = mean_ci([0.8, 0.9, 1.0])
        >>> round(m, 3), round(h, 3)
        (0.9, 0.248)
    """
    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return mean, 0.0
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    return mean, T_95.get(n - 1, 1.96) * std / math.sqrt(n)


@dataclass
class MethodResult:
    """Per-seed results of one method (the shape of ``results.json``'s entries)."""

    seeds: list[int] = field(default_factory=list)
    sr_id: list[float] = field(default_factory=list)
    sr_ood: list[float] = field(default_factory=list)
    er_id: list[float] = field(default_factory=list)
    er_ood: list[float] = field(default_factory=list)

    def add(self, seed: int, metrics: Mapping[str, float], sr: str, prefix: str = "") -> None:
        self.seeds.append(int(seed))
        for split in ("id", "ood"):
            getattr(self, f"sr_{split}").append(float(metrics[f"eval/{split}/{prefix}{sr}"]))
            getattr(self, f"er_{split}").append(float(metrics[f"eval/{split}/{prefix}reward"]))


def collect_results(cfg: DictConfig, out: Path, stages: Sequence[Stage]) -> dict[str, MethodResult]:
    """Row name -> per-seed results, from the ``eval.json`` of each run that has one (the others
    are left out); the random policy's from the No-map runs."""
    sr = cfg.eval.sr_metric
    results: dict[str, MethodResult] = {}
    for stage in stages:
        if not stage.name.startswith(("seed_", "privileged")) or stage.name.endswith("/stage1"):
            continue
        if not _outputs_exist(stage):  # not run (yet): report_only over a partial run
            continue
        run = stage.name.rsplit("/", 1)[-1]
        data = json.loads((stage.run_dir / "eval.json").read_text())
        seed = cfg.seeds[0] if run == "privileged" else int(stage.name.split("/")[0][5:])
        results.setdefault(NAMES[run], MethodResult()).add(seed, data, sr)
        if f"eval/id/random/{sr}" in data and run == "no_map":
            results.setdefault(NAMES["random"], MethodResult()).add(seed, data, sr, "random/")
    order = [n for n in NAMES.values() if n in results]
    return {n: results[n] for n in order}


def results_json(
    cfg: DictConfig, results: Mapping[str, MethodResult], wall_s: float, command: str
) -> dict:
    """The study's ``results.json``: task, frames, commit, command, wall time and per-method lists."""
    return {
        "task": cfg.task,
        "frames": int(cfg.ppo.stage1_frames + cfg.ppo.stage2_frames),
        "commit": _commit(),
        "command": command,
        "wall_s": round(float(wall_s), 1),
        "methods": {name: vars(r) for name, r in results.items()},
    }


def _commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=True,
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        return out.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def format_table(results: Mapping[str, MethodResult], sr_metric: str) -> str:
    """Markdown: SR (percent) and ER per method and split, mean ± 95 % CI half-width over seeds,
    and the paper's Table II SR beside (its own tasks and budget)."""

    def cell(values: Sequence[float], scale: float, digits: int) -> str:
        m, h = mean_ci(values)
        return f"{m * scale:.{digits}f}" + (f" ± {h * scale:.{digits}f}" if len(values) > 1 else "")

    lines = [
        "| Method | seeds | SR ID (%) | SR OOD (%) | ER ID | ER OOD | paper SR ID / OOD |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        paper = PAPER_TABLE_II.get(name)
        ref = f"{paper[0]:.2f} / {paper[1]:.2f}" if paper else "-"
        lines.append(
            f"| {name} | {len(r.seeds)} | {cell(r.sr_id, 100, 1)} | {cell(r.sr_ood, 100, 1)} | "
            f"{cell(r.er_id, 1, 2)} | {cell(r.er_ood, 1, 2)} | {ref} |"
        )
    lines.append("")
    lines.append(
        f"SR: `{sr_metric}` (success on an episode's last step), ER: episode return of the normalised "
        "dense reward; mean ± half-width of the 95 % confidence interval over seeds (Student's t)."
    )
    return "\n".join(lines) + "\n"


def curves(cfg: DictConfig, out: Path, stages: Sequence[Stage]) -> dict[str, dict[str, list]]:
    """Per method and metric (``sr_id`` ...), one ``(frames, value)`` curve per seed. Map-RL's
    curves continue its stage-1 run's (stage-2 frames are counted after the stage-1 ones)."""
    from sbp_rl.curves import read_scalar

    sr = cfg.eval.sr_metric
    metrics = {
        "sr_id": f"eval/id/{sr}",
        "sr_ood": f"eval/ood/{sr}",
        "er_id": "eval/id/reward",
        "er_ood": "eval/ood/reward",
    }
    out_curves: dict[str, dict[str, list]] = {}
    for stage in stages:
        run = stage.name.rsplit("/", 1)[-1]
        if run not in ("privileged", "no_map", "map_offline", "image_rl"):
            continue
        if not _outputs_exist(stage):  # not finished: its curve would end early
            continue
        stage1 = stage.run_dir.parent / "stage1"
        n1 = int(cfg.ppo.stage1_frames)
        for key, metric in metrics.items():
            points = read_scalar(stage.run_dir, metric)
            if run == "map_offline":  # stage 2 counts its frames from 0: after stage 1's
                head = [(f, v) for f, v in read_scalar(stage1, metric) if f <= n1]
                points = head + [(f + n1, v) for f, v in points]
            elif run == "no_map":  # stage 1's run continued; where its logs went, both folders
                points = sorted(dict(read_scalar(stage1, metric) + points).items())
            out_curves.setdefault(NAMES[run], {}).setdefault(key, []).append(points)
    return out_curves


CURVE_PANELS = {"sr_id": "SR (%) ID", "sr_ood": "SR (%) OOD", "er_id": "ER ID", "er_ood": "ER OOD"}
"""The report's curves: SR and ER on the ID and OOD scenes."""


def write_report(
    cfg: DictConfig, out: Path, stages: Sequence[Stage], wall_s: float, command: str
) -> str:
    """``results.json``, ``tables.md`` and ``curves.png`` in ``out`` (and ``report_dir``); returns
    the table."""
    from sbp_rl._io import atomic_write
    from sbp_rl.curves import plot_curves

    results = collect_results(cfg, out, stages)
    table = format_table(results, cfg.eval.sr_metric)
    data = results_json(cfg, results, wall_s, command)
    targets = [out] + (
        [Path(hydra.utils.to_absolute_path(cfg.report_dir))] if cfg.report_dir else []
    )
    for folder in targets:
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write(
            folder / "results.json",
            lambda tmp: Path(tmp).write_text(json.dumps(data, indent=2) + "\n"),
        )
        atomic_write(folder / "tables.md", lambda tmp: Path(tmp).write_text(table))
        plot_curves(
            curves(cfg, out, stages),
            folder / "curves.png",
            CURVE_PANELS,
            scale={"sr_id": 100.0, "sr_ood": 100.0},
        )
    return table


# --------------------------------------------------------------------------------------------- #
# The job
# --------------------------------------------------------------------------------------------- #
def run_all(
    stages: Sequence[Stage],
    out: Path,
    base: Path,
    keys: dict[str, str],
    report: Callable[[str], None],
) -> dict[str, float]:
    """Run (or skip) every stage in order; each stage's key includes those of the stages it reads."""
    timings: dict[str, float] = {}
    for index, stage in enumerate(stages, 1):
        upstream = "|".join(keys[name] for name in stage.after)
        key = keys[stage.name] = stage.key(upstream)
        log = out / "logs" / f"{stage.name.replace('/', '_')}.log"
        head = f"[{index}/{len(stages)}] {stage.name}: {stage.what}"
        if is_done(stage, key):
            timings[stage.name] = float((read_marker(stage) or {}).get("seconds") or 0.0)
            report(f"{head}: done already ({timings[stage.name]:.0f} s), skipped")
        else:
            report(f"{head} (log: {log})")
            timings[stage.name] = run_stage(stage, key, log, cwd=base)
            report(f"    {timings[stage.name]:.0f} s")
    return timings


def finished_timings(stages: Sequence[Stage]) -> dict[str, float]:
    """Seconds of each stage that has finished (its marker says done), from its marker."""
    out = {}
    for stage in stages:
        marker = read_marker(stage)
        if marker and marker.get("done") and _outputs_exist(stage):
            out[stage.name] = float(marker.get("seconds") or 0.0)
    return out


@hydra.main(config_path="", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig
    from hydra.utils import get_original_cwd

    from sbp_rl._io import atomic_write
    from sbp_rl.run_lock import lock_run_dir

    out = Path.cwd()
    python = cfg.python or sys.executable
    base = Path(get_original_cwd())
    check_methods(cfg)
    lock_run_dir(out)  # one job per run dir (each stage locks its own folder too)
    # SIGTERM (a scheduler's stop, kill): exit through the stages' cleanup, which ends the running one
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))
    keys: dict[str, str] = {}

    def say(line: str) -> None:
        print(line, flush=True)

    maps = map_stages(cfg, out, python)
    stages = ppo_stages(cfg, out, python)
    if cfg.report_only:  # the report of the stages that have finished, nothing run
        timings = finished_timings([*maps, *stages])
    else:
        timings = run_all(maps, out, base, keys, say)
        map_file_pattern(out / "maps", scene_ids(cfg))
        timings |= run_all(stages, out, base, keys, say)

    wall = sum(timings.values())
    hydra_cfg = HydraConfig.get()
    command = " ".join(
        ["python recipes/quickstart/quickstart.py"]
        + (
            [f"--config-name {hydra_cfg.job.config_name}"]
            if hydra_cfg.job.config_name != "config"
            else []
        )
        + list(hydra_cfg.overrides.task)
    )
    table = write_report(cfg, out, stages, wall, command)
    summary = {"timings_s": timings, "total_s": wall}
    atomic_write(out / "quickstart.json", lambda tmp: Path(tmp).write_text(json.dumps(summary)))
    print()
    print(table)
    print(f"compute: {wall / 60:.1f} min over {len(timings)} stages")
    print(
        f"run dir: {out}\n  table: {out / 'tables.md'}  results: {out / 'results.json'}  curves: {out / 'curves.png'}"
    )


if __name__ == "__main__":
    main()
