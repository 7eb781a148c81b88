"""The BC study: demonstrations, maps, every BC method for every seed, evaluation, tables, curves.

Each stage is a recipe run in a subprocess with Hydra overrides, under this run's folder
(:mod:`sbp_rl.train.stages`: a rerun skips finished stages and resumes interrupted ones):

1. ``demos``: recipes/collect_demos, the task's scripted expert on the training scenes;
2. ``maps_train`` / ``maps_ood`` (with Map-BC among the methods): recipes/build_maps on the
   training scenes (decoder pre-training, then the other scenes with it frozen) and on the OOD
   scenes;
3. per seed ``s`` and method ``m`` (``seed_<s>/<m>/``): recipes/bc with ``model.method=m``
   (``preset=cpu``), the same demonstrations, steps and hyperparameters for every method, with
   an ID / OOD evaluation every ``eval.interval_steps`` and at the end;
4. the report: ``results.json``, ``tables.md`` (mean and 95 % interval per cell, the
   paper's Table I beside), ``curves.png`` (SR against training steps) and ``media.md`` (each
   method's last OOD video of the first seed, and the map's heat map of that episode's target),
   in the run dir and in ``report_dir``.

``jobs`` stages run at once (2 on 2 cores: each BC run uses one torch thread).

    python recipes/bc_study/bc_study.py                    # the study (docs/results/bc)
    python recipes/bc_study/bc_study.py seeds=[0] methods=[map_bc,image_bc]  # a smaller one
"""

from __future__ import annotations

import json
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import hydra
from omegaconf import DictConfig

from sbp_rl.mapping.map_set import MAP_FILE
from sbp_rl.runs import check_known_keys
from sbp_rl.train import paper
from sbp_rl.train.eval_files import BC_METHODS, RANDOM
from sbp_rl.train.schemas import register_schemas
from sbp_rl.train.stages import (
    Stage,
    finished_timings,
    outputs_exist,
    override,
    plain,
    recipe,
    run_all,
)
from sbp_rl.train.study import (
    MethodResult,
    format_table,
    map_file_pattern,
    map_stages,
    results_json,
    scene_ids,
    write_report_files,
)

register_schemas()  # the config's types: defaults: [bc_study_schema] in config.yaml

OBS_MODES = {
    "map_bc": "rgb",
    "image_bc": "rgb",
    "point_cloud": "rgb+depth+segmentation",
    "uplifted": "rgb+depth+segmentation",
    "proprio_bc": "state_dict",
}
"""The eval env's observation per method: what its policy reads, and no more (rendering is the
cost of an evaluation)."""


def check_methods(cfg: DictConfig) -> list[str]:
    """The configured ``methods``, checked against recipes/bc's, with the other keys a run of
    the study would only trip over at its end (seeds, jobs, the SR metric)."""
    check_known_keys(cfg, "bc_study")
    methods = list(cfg.methods)
    unknown = [m for m in methods if m not in BC_METHODS]
    if unknown or not methods:
        raise ValueError(f"methods: unknown {unknown} or none; known: {list(BC_METHODS)}")
    if not cfg.seeds:
        raise ValueError("seeds: give at least one BC seed")
    for key in ("methods", "seeds"):
        if len(set(cfg[key])) != len(cfg[key]):
            raise ValueError(f"{key}: {list(cfg[key])} repeats an entry (each run has one folder)")
    if cfg.jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {cfg.jobs}")
    if cfg.eval.sr_metric not in ("success_at_end", "success_once"):
        raise ValueError(
            f"eval.sr_metric must be success_at_end or success_once, got {cfg.eval.sr_metric!r}"
        )
    return methods


def _env(cfg: DictConfig) -> list[str]:
    e = cfg.env
    return [
        override("env.control_mode", e.control_mode),
        override("env.max_episode_steps", e.max_episode_steps),
        override("env.camera_size", e.camera_size),
        override("env.split", "train"),
        *(override(f"+env.kwargs.{k}", plain(v)) for k, v in e.kwargs.items()),
        *([override("+env.kwargs.scene_id", cfg.scene_id)] if cfg.scene_id is not None else []),
    ]


def demo_stage(cfg: DictConfig, out: Path, python: str) -> Stage:
    """The expert's demonstrations on the training scenes (``demos/train.h5`` and its JSON)."""
    run_dir = out / "demos"
    return Stage(
        "demos",
        f"{cfg.demos.num_episodes} expert demonstrations on the training scenes",
        (
            python,
            recipe("collect_demos"),
            override("hydra.run.dir", run_dir),
            override("seed", cfg.seed),
            override("env.env_id", cfg.task),
            *_env(cfg),
            override("episodes.num_episodes", cfg.demos.num_episodes),
            *([override("episodes.scene_ids", [cfg.scene_id])] if cfg.scene_id is not None else []),
            override("output.path", run_dir / "train.h5"),
            override("output.overwrite", True),
            override("logger.progress_bar", False),
        ),
        run_dir,
        (run_dir / "train.h5", run_dir / "train.json", run_dir / "summary.json"),
    )


def bc_stages(cfg: DictConfig, out: Path, python: str) -> list[Stage]:
    """One recipes/bc run per seed and method, all with the same overrides but the method's."""
    b, e = cfg.bc, cfg.eval
    grid = [override(f"mapping.grid.{k}", plain(v)) for k, v in cfg.maps.grid.items()]
    token = [override(f"model.map_token.{k}", plain(v)) for k, v in b.map_token.items()]
    common = [
        *([override("preset", b.preset)] if b.preset else []),  # null: the paper's sizes
        override("env.env_id", cfg.task),
        *_env(cfg),
        override("data.path", out / "demos" / "train.h5"),
        override("data.batch_size", b.batch_size),
        override("model.state_keys", list(b.state_keys)),
        *token,
        override("optim.total_steps", b.steps),
        override("optim.lr", b.lr),
        override("mapping.map_dir", out / "maps"),
        override("mapping.map_file", MAP_FILE),
        override("mapping.decoder.path", out / "build_maps_train" / "decoder.pt"),
        *grid,
        override("eval.seeds", list(e.seeds)),
        override("eval.episodes_per_seed", e.episodes_per_seed),
        override("eval.interval_steps", e.interval_steps),
        override("eval.temporal_ensemble", e.temporal_ensemble),
        override("eval.max_steps", cfg.env.max_episode_steps),
        override("eval.ood_split", "ood"),
        override("checkpoint.interval", e.interval_steps),
        override("checkpoint.resume", True),
        override("logger.progress_bar", False),
        override("num_threads", 1),
        *b.overrides,
    ]
    stages = []
    for index, seed in enumerate(cfg.seeds):
        for method in check_methods(cfg):
            run_dir = out / f"seed_{seed}" / method
            first = index == 0 and method == cfg.methods[0]
            stages.append(
                Stage(
                    f"seed_{seed}/{method}",
                    f"{BC_METHODS[method]}, {b.steps} steps",
                    (
                        python,
                        recipe("bc"),
                        override("hydra.run.dir", run_dir),
                        override("seed", seed),
                        override("model.method", method),
                        override("env.obs_mode", OBS_MODES[method]),
                        override("eval.random_baseline", bool(e.random_baseline and first)),
                        override("eval.video", bool(e.video and index == 0)),
                        *common,
                    ),
                    run_dir,
                    (run_dir / "eval.json",),
                    resumable=True,
                    unkeyed=("eval.random_baseline=",),  # on the first run of this invocation
                    after=("demos", "maps_train", "maps_ood") if method == "map_bc" else ("demos",),
                )
            )
    return stages


# --------------------------------------------------------------------------------------------- #
# The report
# --------------------------------------------------------------------------------------------- #
def collect_results(cfg: DictConfig, stages: Sequence[Stage]) -> dict[str, MethodResult]:
    """Method name -> per-seed results, from each finished run's ``eval.json`` (in ``methods``
    order, the random policy last)."""
    sr = cfg.eval.sr_metric
    results: dict[str, MethodResult] = {}
    for stage in stages:
        if not stage.name.startswith("seed_") or not outputs_exist(stage):
            continue
        seed_name, method = stage.name.split("/")
        data = json.loads((stage.run_dir / "eval.json").read_text())
        results.setdefault(BC_METHODS[method], MethodResult()).add(int(seed_name[5:]), data, sr)
        if f"eval/id/random/{sr}" in data:
            results.setdefault(RANDOM, MethodResult()).add(int(seed_name[5:]), data, sr, "random/")
    order = [BC_METHODS[m] for m in cfg.methods] + [RANDOM]
    return {name: results[name] for name in order if name in results}


def curves(cfg: DictConfig, stages: Sequence[Stage]) -> dict[str, dict[str, list]]:
    """Per method and metric (``sr_id`` ...), one ``(step, value)`` curve per finished seed."""
    from sbp_rl.curves import read_scalar

    sr = cfg.eval.sr_metric
    metrics = {"sr_id": f"eval/id/{sr}", "sr_ood": f"eval/ood/{sr}"}
    out: dict[str, dict[str, list]] = {}
    for stage in stages:
        if not stage.name.startswith("seed_") or not outputs_exist(stage):
            continue
        name = BC_METHODS[stage.name.split("/")[1]]
        for key, metric in metrics.items():
            out.setdefault(name, {}).setdefault(key, []).append(read_scalar(stage.run_dir, metric))
    return out


def _copy(source: Path, target: Path) -> None:
    """Copy a file atomically (an interrupted report leaves the old copy or none)."""
    import shutil

    from sbp_rl._io import atomic_write

    atomic_write(target, lambda tmp: shutil.copyfile(source, tmp), suffix=target.suffix)


def copy_media(cfg: DictConfig, out: Path, stages: Sequence[Stage], folder: Path) -> str:
    """Copy the first seed's last OOD video of each method into ``folder/videos/<method>.mp4``,
    and the map's heat map of that episode's scene and requested object (the maps stage's
    pictures) into ``folder/heatmaps/``; return a markdown list linking both (``media.md``)."""
    lines = [
        "| Method | OOD episode | video | the map's heat map of the target |",
        "|---|---|---|---|",
    ]
    queries = list(cfg.bc.map_token.queries)
    for stage in stages:
        seed_name, method = stage.name.split("/")
        if seed_name != f"seed_{cfg.seeds[0]}" or not outputs_exist(stage):
            continue
        videos = sorted((stage.run_dir / "videos").glob("ood_*_0.mp4"))
        if not videos:
            continue
        sidecar = videos[-1].with_suffix(".json")
        episode = json.loads(sidecar.read_text()) if sidecar.is_file() else {}
        (folder / "videos").mkdir(parents=True, exist_ok=True)
        video = Path("videos") / f"{method}.mp4"
        _copy(videos[-1], folder / video)
        heat = "-"
        scene, task = episode.get("scene_id"), episode.get("task_id")
        if scene is not None and task is not None and task < len(queries):
            name = f"query_{queries[task].replace(' ', '_')}_ood_{scene:03d}.png"
            source = out / "build_maps_ood" / "figures" / name
            if source.is_file():
                (folder / "heatmaps").mkdir(parents=True, exist_ok=True)
                _copy(source, folder / "heatmaps" / name)
                heat = f"[{queries[task]}, OOD scene {scene}](heatmaps/{name})"
        target = queries[task] if task is not None and task < len(queries) else task
        what = f"seed {episode.get('seed', '-')}, scene {scene}, target {target}"
        lines.append(
            f"| {BC_METHODS[method]} | {what} | [{video.name}]({video.as_posix()}) | {heat} |"
        )
    return "\n".join(lines) + "\n"


CURVE_PANELS = {"sr_id": "SR (%) ID", "sr_ood": "SR (%) OOD"}
"""The report's curves: SR on the ID and OOD scenes against training steps."""


def write_report(
    cfg: DictConfig, out: Path, stages: Sequence[Stage], wall_s: float, command: str
) -> str:
    """``results.json``, ``tables.md``, ``curves.png`` and ``media.md`` in ``out`` (and
    ``report_dir``); returns the table."""
    from sbp_rl._io import atomic_write
    from sbp_rl.train.bc_policy import EXECUTION

    results = collect_results(cfg, stages)
    table = format_table(results, cfg.eval.sr_metric, paper.TABLE_I)
    mode = EXECUTION[bool(cfg.eval.temporal_ensemble)]
    table += f"\nACT's executed actions: {mode} (the paper's: each chunk's first action).\n"
    data = results_json(cfg.task, cfg.bc.steps, results, wall_s, command)  # frames: steps
    targets = [out] + (
        [Path(hydra.utils.to_absolute_path(cfg.report_dir))] if cfg.report_dir else []
    )
    for folder in targets:
        write_report_files(
            folder, data, table, curves(cfg, stages), CURVE_PANELS, xlabel="training steps"
        )
        media = copy_media(cfg, out, stages, folder)
        atomic_write(folder / "media.md", lambda tmp, text=media: Path(tmp).write_text(text))
    return table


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
    lock_run_dir(out)  # one study per run dir (each stage locks its own folder too)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))
    keys: dict[str, str] = {}

    def say(line: str) -> None:
        print(line, flush=True)

    uses_maps = "map_bc" in cfg.methods
    prepare = [
        demo_stage(cfg, out, python),
        *(map_stages(cfg, out, python, all_pictures=True) if uses_maps else []),
    ]
    stages = bc_stages(cfg, out, python)
    summary_path = out / "bc_study.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    start = time.perf_counter()
    if cfg.report_only:
        timings = finished_timings([*prepare, *stages])
    else:
        timings = run_all(prepare, out, base, keys, say, jobs=cfg.jobs)
        if uses_maps:
            map_file_pattern(out / "maps", scene_ids(cfg))
        timings |= run_all(stages, out, base, keys, say, jobs=cfg.jobs)
        # wall-clock time over every invocation (stages run `jobs` at once: their sum is more)
        summary["wall_s"] = summary.get("wall_s", 0.0) + time.perf_counter() - start
    summary["timings_s"] = timings
    hydra_cfg = HydraConfig.get()
    command = " ".join(["python recipes/bc_study/bc_study.py", *hydra_cfg.overrides.task])
    table = write_report(cfg, out, stages, summary.get("wall_s", 0.0), command)
    atomic_write(summary_path, lambda tmp: Path(tmp).write_text(json.dumps(summary)))
    print()
    print(table)
    print(f"run dir: {out}\n  table: {out / 'tables.md'}  curves: {out / 'curves.png'}")


if __name__ == "__main__":
    main()
