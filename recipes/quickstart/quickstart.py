"""The main job and the RL study: maps, PPO with and without the map, evaluation, tables and curves.

One pipeline, two configs: ``config.yaml`` is the main job (one seed; No map, Map-RL over the
pretrained backbone's maps and Map-RL over the oracle's, about 15 minutes on 2 CPU cores) and
``rl_study.yaml`` the whole study (every method, three seeds, the wrist image in every run). Each
stage is a recipe run in a subprocess with Hydra overrides, all under this run's folder:

1. ``maps_train`` / ``maps_val`` / ``maps_test``: recipes/build_maps with ``maps.encoder`` on the
   training scenes (decoder pre-training, then the other scenes with it frozen), then on the
   validation and test scenes; ``oracle/maps_*`` the same with the oracle encoder (``oracle_map``);
2. per seed ``s`` (``seed_<s>/``), each a recipes/ppo run evaluated on the training scenes (ID)
   and the validation scenes while it trains (its curves; every choice is made on them):

   - ``stage1``: stage 1 (proprioception and task id, and with ``image.use`` the wrist image:
     Image-RL), zero map token, ``ppo.stage1_frames``;
   - ``map_offline``: Map-RL, stage 2 from that checkpoint over the offline maps,
     ``ppo.stage2_frames`` more; ``paper_token``: the same with the paper's token (no semantic
     heads); ``oracle_map``: the same over the oracle's maps (the upper bound);
   - ``no_map``: the same stage-1 run continued for those frames (the map-less policy at the
     same budget: with ``image.use``, Image-RL continued);

3. ``privileged``: stage 1 with the object poses and the TCP-to-goal vector in the state, the
   whole budget (one seed);
4. ``seed_<s>/test/<run>``: every final policy evaluated once on the test scenes, whose goals lie
   at least 5 cm from every training goal; ``map_online`` evaluates the Map-RL policy with online
   mapping (Algorithm 1), ``displaced_offline`` / ``displaced_online`` both with the objects moved
   away from where the offline maps show them (``displacement``), ``token_follower`` a scripted
   controller that moves the gripper to the Map-RL policy's token's first centroid (no learning);
5. the report: ``results.json`` and ``tables.md`` (the test table, mean and 95 % interval per
   cell with seeds and episodes bootstrapped, then the validation table) and ``curves.png`` (SR
   and ER on the ID and validation scenes against frames), in the run dir and in ``report_dir``.

``methods`` picks the stages. A finished stage leaves a marker with the key of its command (and
of the stages it depends on); a rerun skips the stages whose key still matches, resumes an
interrupted PPO stage from its newest checkpoint, and redoes a stage whose settings changed.

    python recipes/quickstart/quickstart.py                       # the main job
    python recipes/quickstart/quickstart.py --config-name rl_study  # the study (docs/results/rl)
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

register_schemas()  # the config's types: defaults: [quickstart_schema] in config.yaml

METHODS = (
    "privileged",
    "no_map",
    "map_offline",
    "map_online",
    "displaced",
    "paper_token",
    "oracle_map",
    "token_follower",
)
"""What ``methods`` may hold (``map_online``, ``displaced`` and ``token_follower`` need
``map_offline``)."""
ORACLE = "oracle"
"""The patch encoder of ``oracle_map``'s maps (the simulator's segmentation names)."""


def row_names(cfg: DictConfig) -> dict[str, str]:
    """Row names of the report, by run (what each policy observes)."""
    image = cfg.image.use
    return {
        "privileged": "Privileged state",
        **({"stage1": "Image-RL"} if image else {}),
        "no_map": "Image-RL, continued" if image else "No map",
        "map_offline": "Map-RL (offline)",
        "map_online": "Map-RL (online)",
        "displaced_offline": "Map-RL (offline), objects displaced",
        "displaced_online": "Map-RL (online), objects displaced",
        "paper_token": "Map-RL, paper token (offline)",
        "oracle_map": "Oracle map (offline)",
        "token_follower": "Token follower (offline)",
        "random": "Random policy",
    }


def check_methods(cfg: DictConfig) -> list[str]:
    """The configured ``methods``, checked: known names, and what each needs."""
    check_known_keys(cfg, "quickstart")
    methods = list(cfg.methods)
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"methods: unknown {unknown}; known: {list(METHODS)}")
    for needs_map in ("map_online", "displaced", "token_follower"):
        if needs_map in methods and "map_offline" not in methods:
            raise ValueError(
                f"methods: {needs_map} evaluates the map_offline policy: add map_offline"
            )
    if "oracle_map" in methods and cfg.maps.encoder == ORACLE:
        raise ValueError(
            "methods: oracle_map compares the oracle's maps with maps.encoder's, which is the "
            "oracle: set maps.encoder=efficientnet_lite0 or drop oracle_map"
        )
    if not cfg.seeds:
        raise ValueError("seeds: give at least one PPO seed")
    return methods


def held_out(cfg: DictConfig) -> tuple[str, str]:
    """The validation and test splits (``splits``), checked to be two different splits."""
    val, test = cfg.splits.val, cfg.splits.test
    if val == test or "train" in (val, test):
        raise ValueError(
            f"splits: val={val!r} and test={test!r} must be two held-out splits (not train, "
            "not the same): every choice made on val would otherwise be judged on it"
        )
    return val, test


def all_map_stages(cfg: DictConfig, out: Path, python: str) -> list[Stage]:
    """The maps of ``maps.encoder`` (under ``out``) and, for ``oracle_map``, the oracle's (under
    ``out/oracle``), each of the train, validation and test scenes."""
    splits = held_out(cfg)
    stages = map_stages(cfg, out, python, splits)
    if "oracle_map" in cfg.methods:
        stages += map_stages(cfg, out / ORACLE, python, splits, encoder=ORACLE, prefix="oracle/")
    return stages


def _ppo_common(
    cfg: DictConfig, out: Path, seed: int, encoder: str | None = None, image: bool | None = None
) -> list[str]:
    """The overrides every PPO run of the job shares (task, observation, PPO, evaluation on the
    validation scenes), reading the maps of ``encoder`` (default ``maps.encoder``) and, with
    ``image`` (default ``image.use``), the wrist image."""
    p, e = cfg.ppo, cfg.eval
    image_on = cfg.image.use if image is None else image
    encoder = encoder or cfg.maps.encoder
    root = out if encoder == cfg.maps.encoder else out / encoder
    grid = [override(f"mapping.grid.{k}", plain(v)) for k, v in cfg.maps.grid.items()]
    image = (
        [
            override("env.obs_mode", "rgb"),
            override("env.camera_size", cfg.image.camera_size),
            override("model.use_image", True),
            override("model.image.type", "efficientnet_lite0"),
        ]
        if image_on
        else [override("env.obs_mode", "state_dict")]
    )
    return [
        override("seed", seed),
        override("env.env_id", cfg.task),
        *image,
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
        override("model.map_token.centroid_lattice", plain(p.map_token.centroid_lattice)),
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
        override("eval.random_baseline", False),  # once, in No map's test evaluation
        override("eval.ood_split", cfg.splits.val),
        override("logger.progress_bar", False),
        override("checkpoint.resume", True),
        override("mapping.encoder.type", encoder),
        override("mapping.map_dir", root / "maps"),
        override("mapping.map_file", MAP_FILE),
        override("mapping.decoder.path", root / "build_maps_train" / "decoder.pt"),
        *grid,
    ]


def _maps_read(cfg: DictConfig, encoder: str | None = None) -> tuple[str, ...]:
    """The map stages a PPO run over ``encoder``'s maps reads (all of its splits)."""
    prefix = "" if encoder in (None, cfg.maps.encoder) else f"{encoder}/"
    return tuple(f"{prefix}maps_{split}" for split in ("train", *held_out(cfg)))


def _ppo(
    name: str,
    what: str,
    run_dir: Path,
    args: Sequence[str],
    python: str,
    after: Sequence[str],
    seed_checkpoint: Path | None = None,
) -> Stage:
    """A recipes/ppo stage, after the stages it reads (the maps, a run it starts from)."""
    trains = not any(a.startswith("eval.checkpoint=") for a in args)
    totals = [int(a.split("=", 1)[1]) for a in args if a.startswith("collector.total_frames=")]
    return Stage(
        name,
        what,
        (python, recipe("ppo"), override("hydra.run.dir", run_dir), *args),
        run_dir,
        (run_dir / "eval.json",),
        resumable=True,
        after=tuple(after),
        seed_checkpoint=seed_checkpoint,
        frames=totals[-1] if trains and totals else None,
    )


def _test(
    cfg: DictConfig,
    name: str,
    what: str,
    trained: Stage,
    python: str,
    extra: Sequence[str] = (),
    random: bool = False,
) -> Stage:
    """``trained``'s final policy evaluated once on the test scenes (``<seed>/test/<name>``)."""
    top = trained.name.split("/")[0] if "/" in trained.name else ""
    base = trained.run_dir.parent
    args = [
        override("eval.checkpoint", trained.run_dir / "checkpoints"),
        override("eval.ood_split", cfg.splits.test),
        *extra,
        override("eval.seeds", list(cfg.eval.seeds)),
        override("eval.episodes_per_seed", cfg.eval.episodes_per_seed),
        override("eval.random_baseline", random),
        override("eval.video", False),
        override("logger.progress_bar", False),
    ]
    stage_name = f"{top}/test/{name}" if top else f"test/{name}"
    return _ppo(
        stage_name,
        f"{what}: evaluated on the test scenes",
        base / "test" / name,
        args,
        python,
        after=(*_maps_read(cfg, ORACLE if name == "oracle_map" else None), trained.name),
    )


def ppo_stages(cfg: DictConfig, out: Path, python: str) -> list[Stage]:
    """The PPO runs and evaluations of ``methods``, per seed (see the module docstring)."""
    methods = check_methods(cfg)
    names = row_names(cfg)
    p = cfg.ppo
    n1, n2 = p.stage1_frames, p.stage2_frames
    maps = _maps_read(cfg)
    stages: list[Stage] = []
    if "privileged" in methods:
        args = [
            *_ppo_common(cfg, out, cfg.seeds[0], image=False),  # the state has it all
            override("model.state_keys", [*p.state_keys, *p.privileged_keys]),
            override("curriculum.stage", 1),
            override("collector.total_frames", n1 + n2),
            *p.overrides,
        ]
        what = f"Privileged state (object poses and TCP-to-goal vector), {n1 + n2} frames"
        run = _ppo("privileged", what, out / "privileged", args, python, maps)
        stages += [run, _test(cfg, "privileged", names["privileged"], run, python)]
    needs_stage1 = {"no_map", "map_offline", "paper_token", "oracle_map"} & set(methods)
    # per seed: each run, then its test evaluation (a study in parts reports what has finished);
    # No map (Image-RL continued) first, the comparison every Map-RL variant is measured against
    for seed in cfg.seeds:
        seed_dir = out / f"seed_{seed}"
        common = _ppo_common(cfg, out, seed)
        s1 = seed_dir / "stage1"
        stage1 = f"seed_{seed}/stage1"
        if needs_stage1:
            args = [
                *common,
                override("curriculum.stage", 1),
                override("collector.total_frames", n1),
                *p.overrides,
            ]
            seen = (
                "proprioception, task id and the wrist image"
                if cfg.image.use
                else ("proprioception and task id")
            )
            run = _ppo(stage1, f"stage 1 ({seen}), {n1} frames", s1, args, python, maps)
            stages.append(run)
            if cfg.image.use:
                stages.append(_test(cfg, "stage1", names["stage1"], run, python))
        if "no_map" in methods:
            args = [
                *common,
                override("curriculum.stage", 1),
                override("collector.total_frames", n1 + n2),
                *p.overrides,
            ]
            what = f"{names['no_map']}: stage 1 continued to {n1 + n2} frames"
            run = _ppo(
                f"seed_{seed}/no_map",
                what,
                seed_dir / "no_map",
                args,
                python,
                after=(*maps, stage1),
                seed_checkpoint=s1 / "checkpoints",
            )
            stages.append(run)
            random = cfg.eval.random_baseline
            stages.append(_test(cfg, "no_map", names["no_map"], run, python, random=random))
        stage2 = {
            "map_offline": (None, []),
            "paper_token": (
                None,
                [  # the paper's token: PointNet and attention pool, no semantic heads
                    override("model.map_token.centroids", 0),
                    override("model.map_token.centroid_origin", None),
                    override("model.map_token.centroid_first", None),
                ],
            ),
            "oracle_map": (ORACLE, []),
        }
        for name, (encoder, extra) in stage2.items():
            if name not in methods:
                continue
            args = [
                *(_ppo_common(cfg, out, seed, encoder) if encoder else common),
                override("curriculum.stage", 2),
                override("curriculum.init_from", s1 / "checkpoints"),
                override("mapping.mode", "offline"),
                override("collector.total_frames", n2),
                *([override("eval.video", cfg.eval.video)] if name == "map_offline" else []),
                *extra,
                *p.overrides,
            ]
            what = f"{names[name]}, stage 2 from stage 1, {n2} frames"
            run = _ppo(
                f"seed_{seed}/{name}",
                what,
                seed_dir / name,
                args,
                python,
                after=(*_maps_read(cfg, encoder), stage1),
            )
            stages += [run, _test(cfg, name, names[name], run, python)]
            if name != "map_offline":
                continue
            evals = []
            if "token_follower" in methods:  # a scripted controller on that policy's token
                evals.append(
                    ("token_follower", "offline", [override("eval.policy", "token_follower")])
                )
            if "map_online" in methods:
                evals.append(("map_online", "online", []))
            if "displaced" in methods:
                moved = override("+env.kwargs.displacement", list(cfg.displacement))
                evals += [
                    ("displaced_offline", "offline", [moved]),
                    ("displaced_online", "online", [moved]),
                ]
            for eval_name, mode, moved in evals:
                online = (
                    [override("mapping.clear_free_space", cfg.online.clear_free_space)]
                    if mode == "online"
                    else []
                )
                extra_eval = [override("mapping.mode", mode), *online, *moved]
                stages.append(_test(cfg, eval_name, names[eval_name], run, python, extra_eval))
    return stages


# --------------------------------------------------------------------------------------------- #
# The report
# --------------------------------------------------------------------------------------------- #
def _run_of(stage: Stage) -> tuple[str, bool]:
    """A PPO stage's run name (``map_offline`` ...) and whether it is a test evaluation."""
    parts = stage.name.split("/")
    return parts[-1], "test" in parts[:-1]


def collect_results(
    cfg: DictConfig, out: Path, stages: Sequence[Stage], split: str = "test"
) -> dict[str, MethodResult]:
    """Row name -> per-seed results on ``split`` (``"test"``: the test evaluations; ``"val"``:
    the training runs' last evaluation, on the validation scenes), from the ``eval.json`` of each
    stage that has one (the others are left out); the random policy's from No map's."""
    names = row_names(cfg)
    sr = cfg.eval.sr_metric
    results: dict[str, MethodResult] = {}
    for stage in stages:
        run, is_test = _run_of(stage)
        if is_test != (split == "test") or run not in names:
            continue
        if not outputs_exist(stage):  # not run (yet): report_only over a partial run
            continue
        data = json.loads((stage.run_dir / "eval.json").read_text())
        top = stage.name.split("/")[0]
        seed = int(top[5:]) if top.startswith("seed_") else cfg.seeds[0]
        results.setdefault(names[run], MethodResult()).add(seed, data, sr)
        if f"eval/id/random/{sr}" in data and run == "no_map":
            results.setdefault(names["random"], MethodResult()).add(seed, data, sr, "random/")
    order = [n for n in names.values() if n in results]
    return {n: results[n] for n in order}


CURVED = ("privileged", "stage1", "no_map", "map_offline", "paper_token", "oracle_map")
"""The training runs whose evaluations draw the curves (Map-RL's after its stage 1's)."""


def curves(cfg: DictConfig, out: Path, stages: Sequence[Stage]) -> dict[str, dict[str, list]]:
    """Per method and metric (``sr_id`` ...), one ``(frames, value)`` curve per seed, on the
    training and validation scenes. Stage-2 curves continue their stage-1 run's (stage-2 frames
    are counted after the stage-1 ones)."""
    from sbp_rl.curves import read_scalar

    names = row_names(cfg)
    sr = cfg.eval.sr_metric
    metrics = {
        "sr_id": f"eval/id/{sr}",
        "sr_val": f"eval/ood/{sr}",
        "er_id": "eval/id/reward_per_step",
        "er_val": "eval/ood/reward_per_step",
    }
    out_curves: dict[str, dict[str, list]] = {}
    for stage in stages:
        run, is_test = _run_of(stage)
        if is_test or run not in CURVED or run not in names:
            continue
        if not outputs_exist(stage):  # not finished: its curve would end early
            continue
        stage1 = stage.run_dir.parent / "stage1"
        n1 = int(cfg.ppo.stage1_frames)
        for key, metric in metrics.items():
            points = read_scalar(stage.run_dir, metric)
            if run in ("map_offline", "paper_token", "oracle_map"):  # stage 2 counts from 0
                head = [(f, v) for f, v in read_scalar(stage1, metric) if f <= n1]
                points = head + [(f + n1, v) for f, v in points]
            elif run == "no_map":  # stage 1's run continued; where its logs went, both folders
                points = sorted(dict(read_scalar(stage1, metric) + points).items())
            out_curves.setdefault(names[run], {}).setdefault(key, []).append(points)
    return out_curves


CURVE_PANELS = {"sr_id": "SR (%) ID", "sr_val": "SR (%) val", "er_id": "ER ID", "er_val": "ER val"}
"""The report's curves: SR and ER on the training (ID) and validation scenes."""


def goal_novelty(cfg: DictConfig) -> str:
    """One line: each held-out split's distance to the nearest training goal of the same object."""
    from sbp_rl.envs.tasks.scene_splits import nearest_training_goal

    if cfg.task not in ("TabletopReach-v1", "SequentialPickPlace-v1"):
        return ""
    parts = []
    for split in held_out(cfg):
        d = nearest_training_goal(split) * 100
        parts.append(f"{split} {d.min():.1f} cm at least, {d.mean():.1f} cm on average")
    return (
        "Distance of each goal to the nearest training goal of the same object: "
        + "; ".join(parts)
        + ".\n"
    )


def write_report(
    cfg: DictConfig, out: Path, stages: Sequence[Stage], wall_s: float, command: str
) -> str:
    """``results.json``, ``tables.md`` and ``curves.png`` in ``out`` (and ``report_dir``); returns
    the tables (test, then validation)."""
    test = collect_results(cfg, out, stages, "test")
    val = collect_results(cfg, out, stages, "val")
    table = (
        f"## Test: each final policy evaluated once on the {cfg.splits.test} scenes\n\n"
        + format_table(test, cfg.eval.sr_metric, paper.TABLE_II, held_out=cfg.splits.test)
        + "\n"
        + goal_novelty(cfg)
        + "\n## Validation: the training runs' last evaluation (every choice is made on it)\n\n"
        + format_table(val, cfg.eval.sr_metric, held_out=cfg.splits.val)
    )
    frames = cfg.ppo.stage1_frames + cfg.ppo.stage2_frames
    data = results_json(cfg.task, frames, test, wall_s, command)
    data["validation"] = results_json(cfg.task, frames, val, wall_s, command)["methods"]
    data["splits"] = {"ood": cfg.splits.test, "validation": cfg.splits.val}
    targets = [out] + (
        [Path(hydra.utils.to_absolute_path(cfg.report_dir))] if cfg.report_dir else []
    )
    for folder in targets:
        write_report_files(folder, data, table, curves(cfg, out, stages), CURVE_PANELS)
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
    if cfg.jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {cfg.jobs}")
    lock_run_dir(out)  # one job per run dir (each stage locks its own folder too)
    # SIGTERM (a scheduler's stop, kill): exit through the stages' cleanup, which ends the running one
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))
    keys: dict[str, str] = {}

    def say(line: str) -> None:
        print(line, flush=True)

    maps = all_map_stages(cfg, out, python)
    stages = ppo_stages(cfg, out, python)
    summary_path = out / "quickstart.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    start = time.perf_counter()
    if cfg.report_only:  # the report of the stages that have finished, nothing run
        timings = finished_timings([*maps, *stages])
    else:
        try:
            timings = run_all(maps, out, base, keys, say, jobs=cfg.jobs)
            for root in (out, out / ORACLE) if "oracle_map" in cfg.methods else (out,):
                map_file_pattern(root / "maps", scene_ids(cfg, held_out(cfg)))
            timings |= run_all(stages, out, base, keys, say, jobs=cfg.jobs)
        finally:  # wall-clock time over every invocation, an interrupted part's too (stages
            # run `jobs` at once: their sum is more)
            summary["wall_s"] = summary.get("wall_s", 0.0) + time.perf_counter() - start
            text = json.dumps(summary)
            atomic_write(summary_path, lambda tmp: Path(tmp).write_text(text))
    wall = summary.get("wall_s", 0.0)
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
    summary |= {"timings_s": timings, "stage_s": sum(timings.values())}
    atomic_write(summary_path, lambda tmp: Path(tmp).write_text(json.dumps(summary)))
    print()
    print(table)
    print(
        f"wall-clock: {wall / 60:.1f} min over every run of this job; {len(timings)} stages, "
        f"{summary['stage_s'] / 60:.1f} min of stage time ({cfg.jobs} at once)"
    )
    print(
        f"run dir: {out}\n  table: {out / 'tables.md'}  results: {out / 'results.json'}  curves: {out / 'curves.png'}"
    )


if __name__ == "__main__":
    main()
