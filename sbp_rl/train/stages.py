"""A job of subprocess stages that a rerun resumes: each stage is a recipe run with Hydra
overrides in a folder it owns, and leaves a marker with the key of its command (and of the
stages it reads); a rerun skips the stages whose key still matches, continues an interrupted
resumable stage in its folder, and redoes one whose settings changed. The main job and the
studies (``recipes/quickstart``, ``recipes/bc_study``) are lists of them.

Written here rather than with a workflow library: a stage is one subprocess whose whole process
group must end with the job (collector workers included), and whose completion is its outputs
plus a marker keyed by its command, which is all these jobs need.

    >>> stage = Stage("demo", "say hello", ("python", "-c", "print('hello')"), Path("out"), ())
    >>> len(stage.key()), override("env.split", "train")
    (16, 'env.split=train')
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

__all__ = [
    "MARKER",
    "Stage",
    "StageError",
    "StageProgress",
    "UNKEYED",
    "finished_timings",
    "is_done",
    "outputs_exist",
    "override",
    "plain",
    "read_marker",
    "recipe",
    "run_all",
    "run_stage",
]

MARKER = ".quickstart_stage.json"
"""The marker file of a stage, in its folder (the name the main job has always written)."""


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
        unkeyed (tuple[str, ...]): more override prefixes than :data:`UNKEYED` that leave the
            stage's key alone (an extra evaluation whose presence depends on which stages a
            run holds).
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
    unkeyed: tuple[str, ...] = ()

    def key(self, upstream: str = "", out: Path | None = None) -> str:
        """Digest of the command (interpreter and what leaves results alone, such as videos,
        left out) and of the stages it depends on. Paths under the job's folder ``out`` and
        the recipes' folder count relative to them, so that a job moved or copied to another
        folder or checkout keeps its finished stages."""
        from sbp_rl.cli import recipes_dir

        roots = [(str(recipes_dir().resolve()), "<recipes>")]
        if out is not None:
            roots.insert(0, (str(Path(out).resolve()), "<out>"))
        kept = []
        for arg in self.command[1:]:
            if arg.startswith(UNKEYED + self.unkeyed):
                continue
            for root, name in roots:
                arg = arg.replace(root, name)
            kept.append(arg)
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


def plain(node: Any) -> Any:
    """A config node as plain Python (lists, dicts); anything else unchanged."""
    return OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else node


def recipe(name: str) -> str:
    """Path of ``recipes/<name>/<name>.py`` (:func:`sbp_rl.cli.recipes_dir`)."""
    from sbp_rl.cli import recipes_dir

    return str(recipes_dir() / name / f"{name}.py")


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
    return bool(marker and marker.get("key") == key and marker.get("done") and outputs_exist(stage))


def outputs_exist(stage: Stage) -> bool:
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


def _load_prctl() -> Callable[..., int] | None:
    try:
        import ctypes

        return ctypes.CDLL("libc.so.6", use_errno=True).prctl
    except (OSError, AttributeError):
        return None  # not Linux: an interrupted job still ends its stage (see _run_owned)


_PRCTL = _load_prctl()  # loaded here: a child forked from a threaded job should only call it


def _die_with_parent() -> None:
    """In the child, before its command: SIGTERM when the job dies, even by ``kill -9`` (Linux)."""
    if _PRCTL is not None:
        _PRCTL(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _run_owned(
    command: list[str], out: Any, cwd: Path | None, progress: Callable[[], None] | None = None
) -> int:
    """Run ``command`` in its own process group and wait, calling ``progress`` every second or
    two; if this job is interrupted (Ctrl-C, SIGTERM) or killed, the whole group (the recipe and
    its collector workers) is ended too, so that no orphan keeps writing a stage that a rerun
    resumes."""
    with _LIVE_LOCK:  # a job being stopped starts no new stage (see run_all)
        if _STOPPING.is_set():
            raise StageError("the job is stopping: stage not started")
        proc = subprocess.Popen(
            command,
            stdout=out,
            stderr=subprocess.STDOUT,
            cwd=cwd,
            start_new_session=True,
            preexec_fn=_die_with_parent,
        )
        _LIVE.add(proc)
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
        _end_groups([proc])
        raise
    finally:
        _LIVE.discard(proc)


_LIVE: set[subprocess.Popen] = set()
"""The stages' processes now running (ended together when a job with parallel stages stops)."""
_LIVE_LOCK = threading.Lock()
_STOPPING = threading.Event()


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
        print(f"    {self.stage.name}, {now - self.start:.0f} s: {done}", flush=True)  # noqa: T201 (the job's console)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _end_groups(procs: Sequence[subprocess.Popen], grace: float = 20.0) -> None:
    """SIGTERM to every process group of ``procs`` at once, then SIGKILL to those still alive
    after ``grace`` seconds."""
    for sig, wait in ((signal.SIGTERM, grace), (signal.SIGKILL, 5.0)):
        if sig == signal.SIGKILL:  # the groups whose leader outlived the SIGTERM
            procs = [p for p in procs if p.poll() is None]
        for proc in procs:
            try:
                os.killpg(proc.pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + wait
        for proc in procs:
            try:
                proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass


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


def run_all(
    stages: Sequence[Stage],
    out: Path,
    base: Path,
    keys: dict[str, str],
    report: Callable[[str], None],
    jobs: int = 1,
) -> dict[str, float]:
    """Run (or skip) every stage; each stage's key includes those of the stages it reads.

    With ``jobs > 1`` up to that many stages run at once, each as soon as the stages it reads
    (``after``, those of this list) have finished. After a failure no new stage starts; the
    running ones finish, then the first failure is raised.

    Returns:
        dict[str, float]: seconds per stage (a skipped one: what its marker says).
    """
    from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait

    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    names = [stage.name for stage in stages]
    if len(set(names)) != len(names):
        raise ValueError(
            f"stages share a name: {sorted(n for n in set(names) if names.count(n) > 1)}"
        )
    for stage in stages:
        upstream = "|".join(keys[name] for name in stage.after)
        keys[stage.name] = stage.key(upstream, out)
    listed = set(names)  # an `after` outside the list ran in an earlier run_all
    timings: dict[str, float] = {}

    def one(index: int, stage: Stage) -> float:
        key = keys[stage.name]
        log = out / "logs" / f"{stage.name.replace('/', '_')}.log"
        head = f"[{index}/{len(stages)}] {stage.name}: {stage.what}"
        if is_done(stage, key):
            seconds = float((read_marker(stage) or {}).get("seconds") or 0.0)
            report(f"{head}: done already ({seconds:.0f} s), skipped")
            return seconds
        report(f"{head} (log: {log})")
        seconds = run_stage(stage, key, log, cwd=base)
        report(f"    {stage.name}: {seconds:.0f} s")
        return seconds

    if jobs == 1:
        for index, stage in enumerate(stages, 1):
            timings[stage.name] = one(index, stage)
        return timings
    waiting = list(enumerate(stages, 1))
    failure: BaseException | None = None
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        running: dict[Any, Stage] = {}
        try:
            while waiting or running:
                ready = [
                    (i, st)
                    for i, st in waiting
                    if all(a in timings or a not in listed for a in st.after)
                ]
                while failure is None and ready and len(running) < jobs:
                    i, st = ready.pop(0)
                    waiting.remove((i, st))
                    running[pool.submit(one, i, st)] = st
                if not running:
                    if failure is not None or not waiting:
                        break
                    blocked = [st.name for _, st in waiting]
                    raise StageError(f"stages {blocked} wait for stages that never run")
                done, _ = wait(running, return_when=FIRST_COMPLETED)
                for future in done:
                    stage = running.pop(future)
                    try:
                        timings[stage.name] = future.result()
                    except Exception as err:  # raised once the running ones finish
                        failure = failure or err
        except BaseException:  # interrupted (Ctrl-C, SIGTERM): end the running stages too
            _stop_all()
            raise
        finally:
            _STOPPING.clear()
    if failure is not None:
        raise failure
    return timings


def _stop_all() -> None:
    """Start no new stage, then end every running stage's process group (the worker threads
    then see their stage fail)."""
    with _LIVE_LOCK:
        _STOPPING.set()
        procs = list(_LIVE)
    _end_groups(procs)


def finished_timings(stages: Sequence[Stage]) -> dict[str, float]:
    """Seconds of each stage that has finished (its marker says done), from its marker."""
    out = {}
    for stage in stages:
        marker = read_marker(stage)
        if marker and marker.get("done") and outputs_exist(stage):
            out[stage.name] = float(marker.get("seconds") or 0.0)
    return out
