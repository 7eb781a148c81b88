"""Expert demonstrations for BC, in ManiSkill's trajectory format (``.h5`` + ``.json``).

The task's expert (motion planning or a scripted controller, from :mod:`sbp_rl.envs.experts` or
ManiSkill's own solutions) resets the env into each episode's seed and scene and acts through
``env.step``; ManiSkill's ``RecordEpisode`` records every observation and action. Only solved
episodes are kept (by default). Each episode's JSON entry gets ``scene_id``, ``split`` and
``map_file`` (its offline map, relative to ``mapping.map_dir``), and ``solved`` (the expert
reached success within the task's step limit; ManiSkill's own ``success`` is the env's flag at
the last step). The file is written under a temporary name and moved onto ``output.path`` at the
end; an interrupted run (Ctrl-C, SIGTERM, an error) leaves what it had collected in
``<output>.partial.h5`` / ``.json``. Read the demos with :func:`sbp_rl.data.read_trajectories`.

    python recipes/collect_demos/collect_demos.py
    python recipes/collect_demos/collect_demos.py episodes.num_episodes=100 env.camera_size=128
"""

from __future__ import annotations

import logging
import re
import signal
import sys
import time

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm
from utils import check_config, finalize, make_env, partial_path, run_expert, temp_name

from sbp_rl.data import trajectory_paths
from sbp_rl.run_lock import lock_run_dir
from sbp_rl.runs import write_json
from sbp_rl.train.schemas import register_schemas

log = logging.getLogger(__name__)
register_schemas()  # the config's types: defaults: [collect_demos_schema] in config.yaml


@hydra.main(config_path="", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    start = time.perf_counter()
    plan = check_config(cfg)  # every config problem surfaces here, before any env is built
    # SIGTERM (a scheduler's preemption) unwinds like Ctrl-C, so the collected episodes are saved
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    solve = plan.expert.load()

    # ----------------------------------------------------------------------------------------- #
    # Env, recorded under a temporary name beside the output
    # ----------------------------------------------------------------------------------------- #
    plan.output.parent.mkdir(parents=True, exist_ok=True)
    # one run per output file (two runs of one output.path would replace each other's episodes);
    # holding it, the hidden files of a run killed while recording are nobody's: removed
    lock_run_dir(plan.output.parent, f".{plan.output.name}.lock")
    hidden = re.compile(rf"\.{re.escape(plan.output.stem)}\.[0-9a-f]{{32}}\.tmp\.(h5|json)")
    for stale in plan.output.parent.iterdir():
        if hidden.fullmatch(stale.name):
            stale.unlink(missing_ok=True)
    name = temp_name(plan.output)
    tmp_h5 = plan.output.parent / f"{name}.h5"
    t = time.perf_counter()
    env = make_env(cfg, plan, name)
    build_s = time.perf_counter() - t

    # ----------------------------------------------------------------------------------------- #
    # Episodes
    # ----------------------------------------------------------------------------------------- #
    records, episodes = [], []
    complete = False
    t = time.perf_counter()
    try:
        with tqdm(
            total=len(plan.seeds), desc="demos", unit="ep", disable=not cfg.logger.progress_bar
        ) as bar:
            for i, seed in enumerate(plan.seeds):
                scene_id = plan.scene_of(i)
                outcome = run_expert(env, plan, solve, seed, scene_id)
                keep = (outcome.success or not cfg.episodes.only_successful) and outcome.steps > 0
                env.flush_trajectory(save=keep)
                if keep:
                    records.append(
                        {
                            "seed": seed,
                            "solved": outcome.success,
                            "scene_id": outcome.scene_id,
                            "split": plan.split,
                            "map_file": plan.map_file(outcome.scene_id),
                        }
                    )
                episodes.append(
                    {
                        "seed": seed,
                        "scene_id": outcome.scene_id,
                        "success": outcome.success,
                        "steps": outcome.steps,
                        "failure": outcome.failure,
                        "kept": keep,
                    }
                )
                if outcome.failure:
                    log.info("episode %d (seed %d): %s", i, seed, outcome.failure)
                successes = sum(e["success"] for e in episodes)
                bar.set_postfix(success=f"{successes}/{len(episodes)}", refresh=False)
                bar.update(1)
        complete = True
    finally:
        collect_s = time.perf_counter() - t
        env.close()  # closes the h5 file; RecordEpisode renumbers the saved episodes 0, 1, ...
        successes = sum(e["success"] for e in episodes)
        header = {
            "env_id": plan.env_id,
            "split": plan.split,
            "obs_mode": cfg.env.obs_mode,
            "control_mode": plan.control_mode,
            "camera_size": cfg.env.camera_size,
            "expert": f"{plan.expert.module}.{plan.expert.function}",
            "map_dir": None if plan.maps.root is None else str(plan.maps.root),
            "map_file_pattern": cfg.mapping.map_file,
            "attempted": len(episodes),
            "successes": successes,
            "kept": len(records),
            "complete": complete,
        }
        if not records:  # RecordEpisode wrote no JSON: there is nothing to keep
            for leftover in trajectory_paths(tmp_h5):
                leftover.unlink(missing_ok=True)
            if complete:
                raise RuntimeError(
                    f"collect_demos: none of the {len(episodes)} episodes was kept ({successes} "
                    f"solved, episodes.only_successful={cfg.episodes.only_successful}); nothing "
                    f"was written to {plan.output}"
                )
        else:
            target = plan.output if complete else partial_path(plan.output)
            h5, js = finalize(tmp_h5, target, records, header)
            if not complete:
                log.error(
                    "interrupted after %d episodes; kept %d in %s", len(episodes), len(records), h5
                )

    # ----------------------------------------------------------------------------------------- #
    # Summary
    # ----------------------------------------------------------------------------------------- #
    steps = sum(e["steps"] for e in episodes)
    timings = {
        "env_build_s": build_s,
        "collect_s": collect_s,
        "episodes_per_min": 60 * len(episodes) / collect_s,
        "kept_per_min": 60 * len(records) / collect_s,
        "env_steps_per_s": steps / collect_s,
        "total_s": time.perf_counter() - start,
    }
    summary = {
        **header,
        "success_rate": successes / len(episodes),
        "output": str(h5),
        "metadata": str(js),
        "timings": timings,
        "episodes": episodes,
        "config": OmegaConf.to_container(cfg, resolve=True),
    }
    write_json(cfg.output.summary_file, summary)
    print(
        f"{plan.env_id} ({plan.split or 'no split'}): {successes}/{len(episodes)} solved, kept "
        f"{len(records)} in {h5}; {timings['episodes_per_min']:.1f} episodes/min, "
        f"{timings['env_steps_per_s']:.1f} env steps/s"
    )


if __name__ == "__main__":
    main()
