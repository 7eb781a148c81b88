"""PPO with a persistent 3D latent map (SBP's Map-RL), on ManiSkill3 through TorchRL.

Two-stage curriculum: stage 1 trains an image-only policy whose map token is zero (the fusion's
zero-token mode); stage 2 loads the stage-1 weights, adds the map-token module (frozen decoder,
point aggregator, attention pool) and fine-tunes through the learnable gate. Evaluation reports
the success rate (SR) and episode reward (ER) of the deterministic policy on in-distribution
(training split) and novel (OOD) scenes.

    python recipes/ppo/ppo.py                                    # stage 1 (see config.yaml)
    python recipes/ppo/ppo.py curriculum.stage=2 mapping.mode=online curriculum.init_from=<ckpt>
    python recipes/ppo/ppo.py hydra.run.dir=<run dir> checkpoint.resume=true  # continue a run
    python recipes/ppo/ppo.py eval.checkpoint=<run dir>/checkpoints  # evaluate only, write eval.json
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from sbp_rl.train.schemas import register_schemas

register_schemas()  # the config's types: defaults: [ppo_schema] in config.yaml


@hydra.main(config_path="", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from sbp_rl.run_lock import lock_run_dir

    # one run per run dir (Hydra runs this inside it), taken before the heavy imports: a second
    # launch is refused at once, not 15 s later
    lock_run_dir()
    import contextlib
    import signal
    import sys
    import time
    from pathlib import Path

    import torch
    import tqdm
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf
    from tensordict import TensorDict
    from torchrl._utils import logger as torchrl_logger
    from torchrl._utils import timeit
    from torchrl.checkpoint import StopOnSignal
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE
    from utils import (
        ADDED_KEYS,
        EVAL_CONDITIONS,
        RESUME_GROUPS,
        check_config,
        episode_stats,
        load_eval_checkpoint,
        make_collector,
        write_eval_json,
    )

    from sbp_rl import keys as _keys
    from sbp_rl.checkpoint import (
        checkpoint_path,
        latest_checkpoint,
        load_checkpoint,
        rng_state,
        save_checkpoint,
        set_rng_state,
    )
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
    from sbp_rl.train.collectors import ray_session, reseed
    from sbp_rl.train.eval_files import eval_table
    from sbp_rl.train.evaluation import EvalStats, evaluate, random_policy
    from sbp_rl.train.models import init_map_queries, trainable
    from sbp_rl.train.ppo_env import env_factory, evaluates, shared_text_encoder
    from sbp_rl.train.ppo_models import (
        behaviour_log_ratio,
        fit_state_norm,
        load_stage1,
        make_ppo_models,
        token_effect,
    )
    from sbp_rl.train.scene_maps import eval_splits

    # Evaluation only: the run is the checkpoint's own config, with eval/logger/seed overrides.
    eval_from, evaluated = None, None
    if cfg.eval.checkpoint is not None:
        eval_from, evaluated = load_eval_checkpoint(cfg.eval.checkpoint)
        cfg = eval_only_config(
            cfg, evaluated["config"], HydraConfig.get().overrides.task, eval_from, EVAL_CONDITIONS
        )
        torchrl_logger.info(f"evaluating {eval_from}")

    # Checks first: a bad config fails here, before any env, model or worker exists.
    check_config(cfg)
    resume = cfg.checkpoint.resume and eval_from is None
    # SIGTERM (a scheduler's stop, a job runner ending its stage): exit through the cleanup below,
    # which shuts the collector's workers down; a resume continues from the newest checkpoint
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))
    if eval_from is None:
        check_fresh_checkpoint_dir(cfg.checkpoint.dir, resume)
    resume_from = latest_checkpoint(cfg.checkpoint.dir) if resume else None
    saved = load_checkpoint(resume_from) if resume_from is not None else None
    if saved is not None:
        check_resume(cfg, saved, resume_from, RESUME_GROUPS, added=ADDED_KEYS)
    elif resume:
        torchrl_logger.info(
            f"checkpoint.resume: no checkpoint in {cfg.checkpoint.dir}, starting afresh"
        )
    # the run owns its dir now: .hydra/ records its config (an evaluation's: the one evaluated)
    write_hydra_record(cfg)

    torch.manual_seed(cfg.seed)
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    device = resolve_device(cfg.optim.device)
    policy_device = torch.device(cfg.collector.device) if cfg.collector.device else None

    # Envs of the main process: evaluation on each split ("id" also gives the specs).
    splits = eval_splits(cfg, evaluates(cfg))
    text_encoder = shared_text_encoder(cfg)
    eval_envs = {name: env_factory(cfg, split, text_encoder)() for name, split in splits.items()}
    spec_env = eval_envs["id"]

    # Models, seeded here: building envs may draw from the global generators (one env or two)
    torch.manual_seed(cfg.seed)
    parts, actor, critic = make_ppo_models(cfg, spec_env, device)
    if cfg.curriculum.stage == 2 and saved is None and evaluated is None:
        load_stage1(parts, resolve_checkpoint(cfg.curriculum.init_from, "curriculum.init_from"))
        init_map_queries(cfg, parts)
    elif saved is None and evaluated is None:  # a fresh stage 1: the state statistics
        fit_state_norm(parts, spec_env, cfg.model.state_norm_steps, cfg.seed)
    params = trainable(parts)
    optim = torch.optim.Adam(
        params, lr=cfg.optim.lr, eps=cfg.optim.eps, weight_decay=cfg.optim.weight_decay
    )

    # Loss and advantage
    adv_module = GAE(
        gamma=cfg.loss.gamma,
        lmbda=cfg.loss.gae_lambda,
        value_network=critic,
        average_gae=False,
        # Stage 2: plain batches for the critic, so samples sharing a map are encoded once.
        deactivate_vmap=cfg.curriculum.stage == 2,
    )
    loss_module = ClipPPOLoss(
        actor_network=actor,
        # the value head alone: it reads the embedding of the actor's pass, so the shared encoder
        # (the map token's) runs once per minibatch, not twice (TorchRL's shared-parameter pattern)
        critic_network=parts["critic"],
        clip_epsilon=cfg.loss.clip_epsilon,
        loss_critic_type=cfg.loss.loss_critic_type,
        entropy_bonus=cfg.loss.entropy_coeff > 0,
        entropy_coeff=cfg.loss.entropy_coeff,
        critic_coeff=cfg.loss.critic_coeff,
        normalize_advantage=cfg.loss.normalize_advantage,
    )
    loss_forward = loss_module
    if cfg.compile.compile:
        loss_forward = torch.compile(loss_module, mode=cfg.compile.mode)

    # State of the run: afresh or from the newest checkpoint.
    iteration, collected_frames, num_updates = 0, 0, 0
    logger_state = None
    if saved is not None:
        parts.load_state_dict(saved["model"])
        optim.load_state_dict(saved["optimizer"])
        iteration, collected_frames = saved["iteration"], saved["collected_frames"]
        num_updates = saved["num_updates"]
        logger_state = saved["logger"]
        set_rng_state(saved["rng"])
        torchrl_logger.info(f"resumed from {resume_from} at {collected_frames} frames")
    if evaluated is not None:
        parts.load_state_dict(evaluated["model"])
        collected_frames = evaluated["collected_frames"]
    run_name = f"{cfg.logger.exp_name}_{cfg.env.env_id}_stage{cfg.curriculum.stage}"
    logger = make_logger(cfg, "PPO", run_name, "ppo_logging", logger_state)

    total_frames = cfg.collector.total_frames
    frames_per_batch = cfg.collector.frames_per_batch
    num_mini_batches = frames_per_batch // cfg.loss.mini_batch_size
    total_updates = (total_frames // frames_per_batch) * cfg.loss.ppo_epochs * num_mini_batches

    random_stats: dict[str, EvalStats] = {}  # the random policy never changes: evaluated once

    act = actor  # what the evaluations run
    if cfg.eval.policy == "token_follower":  # the scripted reference over the same token
        from sbp_rl.modules.policy.token_follower import TokenFollower

        act = TokenFollower(
            parts["map_token"], spec_env.action_spec.shape[-1], gain=cfg.eval.follower_gain
        )

    def run_eval() -> EvalStats:
        actor.eval()
        out = EvalStats()
        bank = parts["map_token"] if cfg.mapping.mode == "offline" else None
        for name, env in eval_envs.items():
            if bank is not None:
                bank.use(name)  # this split's offline maps
            args = {
                "seeds": list(cfg.eval.seeds),
                "episodes_per_seed": cfg.eval.episodes_per_seed,
                "max_steps": cfg.eval.max_steps,
            }
            videos = video_paths(cfg, name, collected_frames)
            with timeit(f"eval/{name}"):
                bar = f"eval {name}" if cfg.logger.progress_bar else None
                camera = cfg.model.camera if cfg.model.use_image else None  # the policy's view
                stats = evaluate(act, env, **args, videos=videos, progress=bar, camera=camera)
            out.add(f"eval/{name}/", stats)
            if logger is not None:
                for k, path in enumerate(videos):
                    logger.log_video(f"eval/{name}/video_{k}", path, step=collected_frames)
            if cfg.eval.random_baseline:
                if name not in random_stats:
                    random_stats[name] = evaluate(random_policy(env), env, **args)
                out.add(f"eval/{name}/random/", random_stats[name])
        if bank is not None:
            bank.use("id")
        actor.train()
        return out

    last_saved = {"iteration": None}  # the iteration of the newest checkpoint this run wrote

    def save(final: bool) -> None:
        last_saved["iteration"] = iteration
        state = {
            "stage": cfg.curriculum.stage,
            "iteration": iteration,
            "collected_frames": collected_frames,
            "num_updates": num_updates,
            "model": parts.state_dict(),
            "optimizer": optim.state_dict(),
            "rng": rng_state(),
            "logger": logger.state_dict() if logger is not None else None,
            "config": OmegaConf.to_container(cfg, resolve=True),
            "final": final,
        }
        save_checkpoint(  # the evaluated weights stay, so that eval.json names a file
            checkpoint_path(cfg.checkpoint.dir, iteration),
            state,
            keep=cfg.checkpoint.keep,
            protect=[eval_checkpoint] if eval_checkpoint is not None else [],
        )

    remaining = 0 if eval_from is not None else total_frames - collected_frames
    last_eval = EvalStats()
    eval_checkpoint = eval_from if eval_from is not None else resume_from
    eval_frames = collected_frames  # when last_eval was measured
    # Collection (and the Ray runtime of collector.backend=ray) ends cleanly, errors included.
    backend = cfg.collector.backend
    ray_async = backend == "ray" and not cfg.collector.ray.sync
    reseed_each_batch = cfg.collector.reseed_each_batch and not ray_async
    runtime = ray_session(cfg.collector) if remaining > 0 else contextlib.nullcontext()
    with runtime, contextlib.ExitStack() as cleanup:
        if remaining > 0:
            collector = make_collector(cfg, actor, remaining, policy_device, device, text_encoder)
            cleanup.callback(collector.shutdown)
            if cfg.collector.reseed_each_batch:
                reseed(collector, derived_seed(cfg.seed, iteration), backend)
            pbar = tqdm.tqdm(
                total=total_frames, initial=collected_frames, disable=not cfg.logger.progress_bar
            )
            start = time.perf_counter()
            run_frames = 0
            collector_iter = iter(collector)
            # SIGTERM (a scheduler's stop, the main job ending a stage) asks for a stop: the batch
            # in hand is trained, saved and the run exits; if the workers went with the signal,
            # the iteration before is what is saved. checkpoint.resume=true continues from it.
            stop = cleanup.enter_context(StopOnSignal((signal.SIGTERM,)))
            while not stop.requested:
                collect_start = time.perf_counter()
                try:
                    with timeit("collecting"):
                        data = next(collector_iter, None)
                except Exception:
                    if stop.requested:  # the signal reached the workers too
                        break
                    raise
                if data is None:
                    break
                collect_time = time.perf_counter() - collect_start
                frames = data.numel()
                collected_frames += frames
                run_frames += frames
                log = episode_stats(data)
                data = data.to(device)

                with timeit("training"):
                    losses = TensorDict(batch_size=[cfg.loss.ppo_epochs, num_mini_batches])
                    for epoch in range(cfg.loss.ppo_epochs):
                        with torch.no_grad():
                            data = adv_module(data)
                        flat = data.reshape(-1)
                        order = torch.randperm(flat.numel(), device=flat.device)
                        for k, idx in enumerate(order.split(cfg.loss.mini_batch_size)):
                            batch = flat[idx]
                            alpha = (
                                1.0 - num_updates / total_updates if cfg.optim.anneal_lr else 1.0
                            )
                            for group in optim.param_groups:
                                group["lr"] = cfg.optim.lr * alpha
                            if cfg.loss.anneal_clip_epsilon:
                                loss_module.clip_epsilon.copy_(
                                    cfg.loss.clip_epsilon * (1.0 - num_updates / total_updates)
                                )
                            if epoch == 0 and k == 0:
                                log["train/behaviour_log_ratio"] = behaviour_log_ratio(actor, batch)
                            num_updates += 1
                            loss = loss_forward(batch)
                            total = loss["loss_objective"] + loss["loss_critic"]
                            if "loss_entropy" in loss.keys():
                                total = total + loss["loss_entropy"]
                            optim.zero_grad(set_to_none=True)
                            total.backward()
                            grad_norm = torch.nn.utils.clip_grad_norm_(
                                params, cfg.optim.max_grad_norm
                            )
                            optim.step()
                            losses[epoch, k] = (
                                loss.select(
                                    "loss_objective",
                                    "loss_critic",
                                    *(["loss_entropy"] if "loss_entropy" in loss.keys() else []),
                                )
                                .detach()
                                .set("grad_norm", grad_norm.detach())
                            )
                if not ray_async:  # async Ray workers get theirs as they hand in a batch
                    collector.update_policy_weights_()
                iteration += 1

                for key, value in losses.apply(lambda x: x.float().mean(), batch_size=[]).items():
                    log[f"train/{key}"] = value.item()
                log["train/lr"] = optim.param_groups[0]["lr"]
                log["train/clip_epsilon"] = float(loss_module.clip_epsilon)
                if "map_token" in parts:
                    log["train/map_gate"] = parts["fusion"].gate.mean().item()
                    log["train/map_token_effect"] = token_effect(parts, data.reshape(-1)[:500])
                    keys = set(data.keys(True))
                    mask_key, latent = ("next", *_keys.MAP_MASK), _keys.MAP_LATENT
                    if mask_key in keys:
                        log["train/map_observed"] = data[mask_key].float().mean().item()
                    if latent in keys and ("next", *latent) in keys:
                        # online mapping: the share of steps whose update refitted the map
                        changed = data.get(("next", *latent)) != data.get(latent)
                        updated = changed.flatten(data.ndim).any(-1)
                        log["train/map_updated"] = updated.float().mean().item()
                log["time/fps"] = run_frames / (time.perf_counter() - start)
                log["time/collect_fps"] = frames / collect_time

                last = collected_frames >= total_frames
                interval = cfg.eval.interval_frames
                if (
                    interval
                    and collected_frames // interval > (collected_frames - frames) // interval
                ) or (last and cfg.eval.at_end):
                    last_eval, eval_frames = run_eval(), collected_frames
                    log.update(last_eval)
                    eval_checkpoint = checkpoint_path(cfg.checkpoint.dir, iteration)
                log.update(timer_means("time"))
                timeit.erase()
                if logger is not None:
                    logger.log_metrics(log, step=collected_frames)
                sr = last_eval.get("eval/id/success_once", log.get("train/success_at_end"))
                pbar.update(frames)
                pbar.set_postfix(
                    fps=f"{log['time/fps']:.0f}", sr="-" if sr is None else f"{sr:.2f}"
                )
                if last or iteration % cfg.checkpoint.interval == 0 or stop.requested:
                    save(final=last)
                if not last and reseed_each_batch and not stop.requested:
                    reseed(collector, derived_seed(cfg.seed, iteration), backend)
            pbar.close()
            if stop.requested:
                if last_saved["iteration"] != iteration:
                    save(final=False)
                torchrl_logger.info(
                    f"{stop.signal_name}: stopped after iteration {iteration} ({collected_frames} "
                    "frames), saved; checkpoint.resume=true continues the run"
                )
                raise SystemExit(128 + signal.SIGTERM)
            torchrl_logger.info(
                f"{run_frames} frames in {time.perf_counter() - start:.1f} s "
                f"({run_frames / (time.perf_counter() - start):.1f} frames/s)"
            )
        elif cfg.eval.at_end or eval_from is not None:
            last_eval = run_eval()
            if logger is not None:
                logger.log_metrics({**last_eval, **timer_means("time")}, step=collected_frames)

    if last_eval:
        if eval_checkpoint is not None and not Path(eval_checkpoint).is_file():
            eval_checkpoint = None  # the evaluated weights were not saved, or no longer kept
        write_eval_json("eval.json", cfg, last_eval, eval_frames, eval_checkpoint)
        torchrl_logger.info("evaluation (deterministic policy):\n" + eval_table(last_eval))
    for env in eval_envs.values():
        env.close()


if __name__ == "__main__":
    main()
