"""ACT behaviour cloning conditioned on offline 3D latent maps (SBP's Map-BC) and its baselines.

One ACT transformer (chunked actions, smooth-L1 with exponentially decaying weights over the
chunk) and one set of hyperparameters; ``model.method`` picks the observation tokens:
``map_bc`` (image, proprio, task and the map token of the episode's offline map), ``image_bc``
(no map token), ``point_cloud`` (a PointNet token of the egocentric point cloud) or ``uplifted``
(image patch features lifted to 3D tokens, 3D RoPE attention). Evaluation reports the success
rate (SR) and episode reward (ER) of the deterministic policy on in-distribution (training split)
and novel (OOD) scenes, executing the first action of the chunk predicted at each step (the
paper's execution; ``eval.temporal_ensemble=true``: ACT's temporal ensembling instead).

    python recipes/bc/bc.py data.path=demos.h5 mapping.map_dir=maps      # Map-BC (config.yaml)
    python recipes/bc/bc.py data.path=demos.h5 model.method=image_bc     # a baseline
    python recipes/bc/bc.py hydra.run.dir=<run dir> checkpoint.resume=true  # continue a run
    python recipes/bc/bc.py eval.checkpoint=<run dir>/checkpoints        # evaluate only
    torchrun --standalone --nproc_per_node=2 recipes/bc/bc.py data.path=demos.h5  # DDP
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from sbp_rl.train.schemas import register_schemas

register_schemas()  # the config's types: defaults: [bc_schema] in config.yaml


@hydra.main(config_path="", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    import time
    from pathlib import Path

    import torch
    import tqdm
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf
    from torchrl._utils import logger as torchrl_logger
    from torchrl._utils import timeit
    from utils import ADDED_KEYS, RESUME_GROUPS, check_config, check_env, make_eval_env

    from sbp_rl.checkpoint import (
        checkpoint_path,
        latest_checkpoint,
        load_checkpoint,
        rng_state,
        save_checkpoint,
        set_rng_state,
    )
    from sbp_rl.errors import ConfigError
    from sbp_rl.objectives import ACTLoss
    from sbp_rl.run_lock import lock_run_dir
    from sbp_rl.runs import (
        check_fresh_checkpoint_dir,
        check_resume,
        derived_seed,
        eval_only_config,
        make_logger,
        resolve_checkpoint,
        resolve_device,
        timer_means,
        video_paths,
        write_hydra_record,
    )
    from sbp_rl.train.bc_data import load_demos, make_replay_buffer, required_obs
    from sbp_rl.train.bc_policy import EXECUTION, ChunkActor, load_map_bank, make_bc_policy
    from sbp_rl.train.distributed import init_distributed, parameter_digests
    from sbp_rl.train.eval_files import BC_METHODS, eval_table, write_eval_json
    from sbp_rl.train.evaluation import EvalStats, evaluate, random_policy
    from sbp_rl.train.models import init_map_queries, trainable
    from sbp_rl.train.scene_maps import eval_splits

    # Checks first: a bad config fails here, before the data, a model or an env exists.
    eval_only = cfg.eval.checkpoint is not None
    if eval_only:
        ckpt = resolve_checkpoint(cfg.eval.checkpoint, "eval.checkpoint")
        saved = load_checkpoint(ckpt)
        if "dims" not in saved or saved.get("config", {}).get("model", {}).get("method") is None:
            raise ConfigError(f"eval.checkpoint: {str(ckpt)!r} is not a BC checkpoint")
        cfg = eval_only_config(cfg, saved["config"], HydraConfig.get().overrides.task, ckpt)
        check_config(cfg, train=False)
        resume_from = None
    else:
        check_config(cfg)
        check_fresh_checkpoint_dir(cfg.checkpoint.dir, cfg.checkpoint.resume)
        resume_from = latest_checkpoint(cfg.checkpoint.dir) if cfg.checkpoint.resume else None
        saved = load_checkpoint(resume_from) if resume_from is not None else None
        if saved is not None:
            check_resume(
                cfg, saved, resume_from, RESUME_GROUPS, ["optim.total_steps"], added=ADDED_KEYS
            )
        elif cfg.checkpoint.resume:
            torchrl_logger.info(f"checkpoint.resume: no checkpoint in {cfg.checkpoint.dir}, afresh")

    rank, world, rank_device = init_distributed()
    lead = rank == 0  # only the first rank logs, checkpoints and evaluates
    if lead:
        lock_run_dir()  # one run per run dir (Hydra runs this inside it)
        write_hydra_record(cfg)  # the run owns its dir now: .hydra/ records its config
    torch.manual_seed(cfg.seed)
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    device = rank_device if rank_device is not None else resolve_device(cfg.optim.device)

    # Data (training) or the checkpoint's model dimensions (eval only)
    if eval_only:
        dims, camera = saved["dims"], saved["camera"]
    else:
        samples, episodes, dims, camera = load_demos(cfg)
        torchrl_logger.info(f"{samples.shape[0]} demonstration steps of {len(episodes)} episodes")

    # Model and loss
    parts, policy = make_bc_policy(cfg, dims, camera, device)
    load_map_bank(parts, cfg, cfg.env.split)
    init_map_queries(cfg, parts)  # semantic heads, if any (a checkpoint's state replaces them)
    loss_module = ACTLoss(policy, decay=cfg.loss.decay, beta=cfg.loss.beta)
    params = trainable(parts)
    optim = torch.optim.AdamW(params, lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)

    step, logger_state = 0, None
    if saved is not None:
        parts.load_state_dict(saved["model"])
        if not eval_only:
            optim.load_state_dict(saved["optimizer"])
            step, logger_state = saved["step"], saved["logger"]
            set_rng_state(saved["rng"])
            torchrl_logger.info(f"resumed from {resume_from} at step {step}")
        else:
            step = saved["step"]
    run_name = f"{cfg.logger.exp_name}_{cfg.env.env_id}_{cfg.model.method}"
    logger = make_logger(cfg, "BC", run_name, "bc_logging", logger_state) if lead else None

    # Evaluation (first rank only): envs built on first use, the OOD map bank swapped in.
    eval_envs: dict = {}
    random_stats: dict[str, EvalStats] = {}

    def run_eval() -> EvalStats:
        policy.eval()
        out = EvalStats()
        for name, split in eval_splits(cfg).items():
            if name not in eval_envs:
                eval_envs[name] = make_eval_env(cfg, split, camera)
                check_env(eval_envs[name], dims, required_obs(cfg, camera))
            env = eval_envs[name]
            args = {
                "seeds": list(cfg.eval.seeds),
                "episodes_per_seed": cfg.eval.episodes_per_seed,
                "max_steps": cfg.eval.max_steps,
            }
            m = cfg.eval.ensemble_m if cfg.eval.temporal_ensemble else None
            if split != cfg.env.split:
                load_map_bank(parts, cfg, split)
            videos = video_paths(cfg, name, step)
            with timeit(f"eval/{name}"):
                bar = f"eval {name}" if cfg.logger.progress_bar else None
                actor = ChunkActor(policy, env, m)
                stats = evaluate(
                    actor,
                    env,
                    **args,
                    on_reset=actor.reset,
                    videos=videos,
                    progress=bar,
                    camera=camera,
                )
            if split != cfg.env.split:
                load_map_bank(parts, cfg, cfg.env.split)
            out.add(f"eval/{name}/", stats)
            if logger is not None:
                for k, path in enumerate(videos):
                    logger.log_video(f"eval/{name}/video_{k}", path, step=step)
            if cfg.eval.random_baseline:
                if name not in random_stats:
                    random_stats[name] = evaluate(random_policy(env), env, **args)
                out.add(f"eval/{name}/random/", random_stats[name])
        policy.train()
        return out

    def write_results(stats: EvalStats, checkpoint: Path | None, at_step: int) -> None:
        method = BC_METHODS[cfg.model.method]
        write_eval_json(
            "eval.json",
            method,
            cfg.env.env_id,
            stats,
            checkpoint,
            episodes=stats.episodes,
            execution=EXECUTION[bool(cfg.eval.temporal_ensemble)],
            train_steps=at_step,
        )
        torchrl_logger.info("evaluation (deterministic policy):\n" + eval_table(stats))

    if eval_only:
        stats = run_eval()
        if logger is not None:
            logger.log_metrics({**stats, **timer_means("time")}, step=step)
        write_results(stats, ckpt, step)
        for env in eval_envs.values():
            env.close()
        return

    def save(final: bool, digests: list[float] | None = None) -> Path:
        state = {
            "step": step,
            "model": parts.state_dict(),
            "optimizer": optim.state_dict(),
            "rng": rng_state(),
            "logger": logger.state_dict() if logger is not None else None,
            "config": OmegaConf.to_container(cfg, resolve=True),
            "dims": dict(dims),
            "camera": camera,
            "world_size": world,
            "param_digests": digests,
            "final": final,
        }
        path = checkpoint_path(cfg.checkpoint.dir, step)
        # the evaluated weights stay, so that eval.json names a file that exists
        protect = [eval_path] if eval_path is not None else []
        return save_checkpoint(path, state, keep=cfg.checkpoint.keep, protect=protect)

    train_module = loss_module
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel

        ids = [device.index] if device.type == "cuda" else None
        train_module = DistributedDataParallel(
            loss_module, device_ids=ids, forward_sync_buffers=False
        )

    generator = torch.Generator()
    rb = make_replay_buffer(samples, cfg.data.batch_size, generator)
    total = cfg.optim.total_steps
    pbar = tqdm.tqdm(total=total, initial=step, disable=not (lead and cfg.logger.progress_bar))
    last_eval = EvalStats()
    last_path, digests = None, None
    eval_step, eval_path = step, None  # when last_eval was measured, and its checkpoint
    start, run_steps = time.perf_counter(), 0
    while step < total:
        # Each step's minibatch and dropout depend only on (seed, rank, step): resumes exactly.
        seed = derived_seed(cfg.seed, rank, step)
        generator.manual_seed(seed)
        torch.manual_seed(seed)
        with timeit("sampling"):
            batch = rb.sample().to(device)
        with timeit("training"):
            loss = train_module(batch)["loss_act"]
            optim.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(params, cfg.optim.max_grad_norm)
            optim.step()
        step += 1
        run_steps += 1
        last = step >= total
        log = {}
        if step % cfg.logger.log_interval == 0 or last:
            elapsed = time.perf_counter() - start
            log = {
                "train/loss_act": loss.item(),
                "train/grad_norm": grad_norm.item(),
                "train/lr": optim.param_groups[0]["lr"],
                "time/steps_per_s": run_steps / elapsed,
                "time/samples_per_s": run_steps * cfg.data.batch_size * world / elapsed,
            }
        interval = cfg.eval.interval_steps
        if lead and ((interval and step % interval == 0) or (last and cfg.eval.at_end)):
            last_eval, eval_step = run_eval(), step
            log.update(last_eval)
        digests = parameter_digests(params, world) if last else None
        if lead:
            if log:
                log.update(timer_means("time"))
                timeit.erase()
                if logger is not None:
                    logger.log_metrics(log, step=step)
            if last or step % cfg.checkpoint.interval == 0:
                last_path = save(final=last, digests=digests)
                if eval_step == step:
                    eval_path = last_path
            sr = last_eval.get("eval/id/success_once")
            pbar.update(1)
            pbar.set_postfix(loss=f"{loss.item():.4f}", sr="-" if sr is None else f"{sr:.2f}")
    pbar.close()
    if run_steps:
        elapsed = time.perf_counter() - start
        torchrl_logger.info(
            f"{run_steps} steps in {elapsed:.1f} s ({run_steps / elapsed:.2f} steps/s)"
        )
    if lead and not last_eval and cfg.eval.at_end:
        last_eval, eval_step, eval_path = run_eval(), step, last_path
    if lead and last_eval:
        write_results(last_eval, eval_path, eval_step)
    if world > 1:
        import torch.distributed as dist

        if digests is not None and len(set(digests)) > 1:
            raise RuntimeError(f"DDP ranks diverged: parameter digests {digests}")
        dist.barrier()
        dist.destroy_process_group()
    for env in eval_envs.values():
        env.close()


if __name__ == "__main__":
    main()
