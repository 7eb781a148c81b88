"""Build offline latent maps for a set of ManiSkill scenes (SBP's decoder pre-training and map priors).

For every scene: scan it from many camera poses (RGB-D + segmentation), encode the frames into patch
embeddings and back-project the patches (the dataset D). Pre-train one grid per scene jointly with a
shared decoder, then fit the new scenes with that decoder frozen. Save one map file per scene
(``save_map``: the priors of ``LatentMapTransform``), the decoder, a summary (held-out cosine
similarity, localisation error of named objects, timings; JSON + printed table) and pictures (PCA
colours of the decoded vertex features, query heat maps, PLY clouds). ``encoder.name`` picks the
patch encoder: the oracle (the segmentation's names: ground truth, queried by name) or the
pretrained EfficientNet-Lite0 (RGB only, queried by the objects' exemplar features from the
training scans, ``exemplars.pt``). The fit losses,
each scene's held-out cosine and localisation errors, and the pictures also go to the TorchRL
logger (``logger.*``: CSV always, W&B or TensorBoard beside it).

    python recipes/build_maps/build_maps.py
    python recipes/build_maps/build_maps.py scenes.pretrain_ids=[0,1] scan.num_views=8
    python recipes/build_maps/build_maps.py encoder.name=efficientnet_lite0   # real perception
"""

from __future__ import annotations

import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm
from utils import (
    Plan,
    check_config,
    exemplars_path,
    format_table,
    make_encoder,
    make_env,
    object_names,
    reset_scene,
    slug,
    uses_text,
)

from sbp_rl.mapping import (
    build_dataset,
    decode_vertices,
    fit_maps,
    load_decoder,
    localize,
    object_positions,
    pca_colors,
    reconstruction_cosine,
    render_points_png,
    sample_views,
    save_decoder,
    save_map,
    scan_scene,
    similarity_colors,
    vertex_similarity,
    write_ply,
)
from sbp_rl.mapping.exemplars import (
    EXEMPLAR_SOURCE,
    exemplar_queries,
    exemplars_beside,
    load_exemplars,
    save_exemplars,
)
from sbp_rl.mapping.map_set import MapSet
from sbp_rl.modules.latent_map.decoder import LatentDecoder
from sbp_rl.modules.latent_map.hash_grid import HashGridMap
from sbp_rl.paths import resolve_path
from sbp_rl.run_lock import RunLock
from sbp_rl.runs import make_logger, resolve_device, write_json
from sbp_rl.train.schemas import register_schemas

register_schemas()  # the config's types: defaults: [build_maps_schema] in config.yaml


@hydra.main(config_path="", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    start = time.perf_counter()
    plan = check_config(cfg)  # every config problem surfaces here, before any scene is built
    with RunLock("."):  # one run per run dir (two would overwrite each other's maps)
        build(cfg, plan, start)


def build(cfg: DictConfig, plan: Plan, start: float) -> None:
    """Scan, fit and save every scene's map, then the pictures and the summary."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    generator = torch.Generator().manual_seed(cfg.seed)
    device = resolve_device(cfg.fit.device)
    timings: dict[str, float] = {}
    logger = make_logger(cfg, "MAPS", f"{cfg.logger.exp_name}_{cfg.env.split}", "maps_logging")

    # ----------------------------------------------------------------------------------------- #
    # Environment and encoder
    # ----------------------------------------------------------------------------------------- #
    t = time.perf_counter()
    env = make_env(cfg, plan)
    reset_scene(env, plan, plan.scenes[0].scene_id, cfg.seed)
    encoder = make_encoder(cfg, env)
    targets = object_names(cfg, list(object_positions(env)))
    queries = None
    if targets and uses_text(cfg):  # the oracle's space is the text model's: queries by name
        queries = encoder.text_encoder.encode(list(targets))
    elif targets and cfg.decoder.load:  # the training scans' exemplars, made with the decoder
        names, exemplars = load_exemplars(exemplars_path(cfg), encoder.name)
        queries = torch.stack([exemplars[names.index(name)] for name in targets])
    exemplar_scans = []  # the scans exemplars are made from (a pre-training run's, not the oracle's)
    timings["env_build_s"] = time.perf_counter() - t

    # ----------------------------------------------------------------------------------------- #
    # Scan every scene and build its dataset (train views / held-out views)
    # ----------------------------------------------------------------------------------------- #
    train_sets, held_sets, positions, render_seconds = {}, {}, {}, []
    timings["scan_s"] = timings["dataset_s"] = 0.0
    exclude = None if cfg.dataset.exclude_robot else torch.zeros(0, dtype=torch.long)
    with tqdm(total=len(plan.scenes) * cfg.scan.num_views, desc="scan", unit="view") as bar:
        for scene in plan.scenes:
            t = time.perf_counter()
            reset_scene(env, plan, scene.scene_id, cfg.seed)
            views = sample_views(
                cfg.scan.num_views,
                cfg.scan.centre,
                radius=tuple(cfg.scan.radius),
                elevation_deg=tuple(cfg.scan.elevation_deg),
                azimuth_deg=tuple(cfg.scan.azimuth_deg),
                target_jitter=cfg.scan.target_jitter,
                generator=generator,
            )
            scan = scan_scene(env, views, camera=cfg.env.camera, progress=bar.update)
            timings["scan_s"] += time.perf_counter() - t
            t = time.perf_counter()
            data = build_dataset(
                scan,
                encoder,
                scene.slot,
                bounds_min=plan.grid_config.bounds_min,
                bounds_max=plan.grid_config.bounds_max,
                exclude_ids=exclude,
                far=cfg.dataset.far,
                min_valid_fraction=cfg.dataset.min_valid_fraction,
                max_excluded_fraction=cfg.dataset.max_excluded_fraction,
            )
            held_out = torch.randperm(cfg.scan.num_views, generator=generator)[
                : cfg.scan.held_out_views
            ]
            train_sets[scene.scene_id], held_sets[scene.scene_id] = data.split_views(held_out)
            positions[scene.scene_id] = scan.object_positions
            if targets and queries is None:
                exemplar_scans.append(scan)
            render_seconds.append(scan.render_seconds)
            timings["dataset_s"] += time.perf_counter() - t
    env.close()
    render_seconds = torch.cat(render_seconds)
    if exemplar_scans:  # training-time labels of this run's (training) scenes: named as such
        t = time.perf_counter()
        queries = exemplar_queries(
            exemplar_scans, encoder, targets, min_fraction=cfg.query.min_fraction
        )
        path = exemplars_beside(cfg.output.decoder_file)  # where readers of the decoder look
        save_exemplars(path, list(targets), queries, encoder.name)
        del exemplar_scans
        timings["exemplars_s"] = time.perf_counter() - t

    # ----------------------------------------------------------------------------------------- #
    # Decoder pre-training: the pre-training scenes' grids and the shared decoder, jointly
    # ----------------------------------------------------------------------------------------- #
    latent_dim = len(plan.grid_config.resolutions) * plan.grid_config.features_per_level
    if cfg.decoder.load:
        decoder = load_decoder(resolve_path(cfg.decoder.load), device=device)
    else:
        decoder = LatentDecoder(
            latent_dim,
            encoder.embed_dim,
            cfg.decoder.hidden_dim,
            cfg.decoder.num_layers,
            init=cfg.decoder.init,
            device=device,
        )
    grids: dict[str, HashGridMap] = {}
    steps = {"pretrain": cfg.fit.pretrain_steps, "new": cfg.fit.new_steps}
    for group in ("pretrain", "new"):
        scenes = plan.group(group)
        if not scenes:
            continue
        if group == "new":  # the decoder is final from here on: save it before fitting with it
            fingerprint = save_decoder(
                cfg.output.decoder_file,
                decoder,
                encoder_name=encoder.name,
                grid_config=plan.grid_config,
            )
        grids[group] = HashGridMap.from_config(
            plan.grid_config, num_maps=len(scenes), init_scale=cfg.grid.init_scale, device=device
        )
        with tqdm(total=steps[group], desc=f"fit {group}", unit="step") as bar:

            def progress(step: int, loss: float, bar=bar, group=group) -> None:
                bar.set_postfix(loss=f"{loss:.4f}", refresh=False)
                bar.update(1)
                if logger is not None and step % cfg.logger.log_interval == 0:
                    logger.log_scalar(f"fit/{group}/loss", loss, step=step)

            result = fit_maps(
                grids[group],
                decoder,
                torch.cat([train_sets[s.scene_id] for s in scenes]),
                steps=steps[group],
                batch_size=cfg.fit.batch_size,
                lr=cfg.fit.grid_lr,
                decoder_lr=cfg.fit.decoder_lr,
                train_decoder=group == "pretrain",
                generator=generator,
                callback=progress,
            )
        timings[f"fit_{group}_s"] = result.seconds
        timings[f"fit_{group}_ms_per_step"] = 1000 * result.seconds / max(1, steps[group])
    if "new" not in grids:
        fingerprint = save_decoder(
            cfg.output.decoder_file,
            decoder,
            encoder_name=encoder.name,
            grid_config=plan.grid_config,
        )
    if decoder.fingerprint() != fingerprint:
        raise RuntimeError("the decoder changed while fitting the new scenes with it frozen")

    # ----------------------------------------------------------------------------------------- #
    # Evaluate, save the maps, locate the named objects
    # ----------------------------------------------------------------------------------------- #
    t = time.perf_counter()
    rows, scene_reports = [], []
    for scene in plan.scenes:
        grid, sid = grids[scene.group], scene.scene_id
        cosine = float(reconstruction_cosine(grid, decoder, held_sets[sid])[scene.slot])
        path = MapSet(cfg.output.maps_dir).path(cfg.env.split, sid)
        save_map(
            path,
            grid,
            scene.slot,
            encoder_name=encoder.name,
            embed_dim=encoder.embed_dim,
            decoder=decoder,
        )
        errors, found = {}, {}
        for i, (name, actor) in enumerate(targets.items()):
            xyz, score = localize(
                grid, decoder, queries[i].to(device), scene.slot, top_k=cfg.query.top_k
            )
            found[name] = xyz.cpu()
            errors[name] = float((xyz.cpu() - positions[sid][actor]).norm())
        scene_reports.append(
            {
                "scene_id": sid,
                "group": scene.group,
                "map_file": str(path),
                "train_points": len(train_sets[sid]),
                "held_out_points": len(held_sets[sid]),
                "held_out_cosine": cosine,
                "localisation_error_m": errors,
                "located_at": {k: v.tolist() for k, v in found.items()},
                "true_position": {k: positions[sid][a].tolist() for k, a in targets.items()},
            }
        )
        if logger is not None:
            logger.log_metrics(
                {
                    "maps/held_out_cosine": cosine,
                    **{f"maps/localisation_error_m/{k}": v for k, v in errors.items()},
                },
                step=sid,
            )
        rows.append(
            {
                "scene": sid,
                "group": scene.group,
                "train pts": len(train_sets[sid]),
                "held-out pts": len(held_sets[sid]),
                "held-out cos": cosine,
                **{f"err {k} (m)": v for k, v in errors.items()},
            }
        )
    timings["evaluate_s"] = time.perf_counter() - t

    # ----------------------------------------------------------------------------------------- #
    # Pictures: PCA colours of the decoded vertices (PNG + PLY) and query heat maps
    # ----------------------------------------------------------------------------------------- #
    t = time.perf_counter()
    figures = Path(cfg.output.figures_dir)
    drawn = cfg.pictures.scene_ids
    if drawn is None:
        drawn = [g[0].scene_id for g in (plan.group("pretrain"), plan.group("new")) if g]
    viewpoints = [tuple(v) for v in cfg.pictures.viewpoints]
    for scene in (s for s in plan.scenes if s.scene_id in drawn):
        grid, stem = grids[scene.group], f"{cfg.env.split}_{scene.scene_id:03d}"
        coords, features, _ = decode_vertices(grid, decoder, scene.slot)
        colors = pca_colors(features)
        render_points_png(
            figures / f"pca_{stem}.png",
            coords,
            colors,
            viewpoints=viewpoints,
            point_size=cfg.pictures.point_size,
            dpi=cfg.pictures.dpi,
            title=f"{cfg.env.task} {stem} ({scene.group}): PCA of decoded features",
        )
        write_ply(figures / f"pca_{stem}.ply", coords, colors)
        if logger is not None:
            logger.log_image(f"maps/pca_{stem}", figures / f"pca_{stem}.png", step=scene.scene_id)
        for i, (name, actor) in enumerate(targets.items()):
            coords, sim = vertex_similarity(grid, decoder, queries[i].to(device), scene.slot)
            report = next(r for r in scene_reports if r["scene_id"] == scene.scene_id)
            query_png = figures / f"query_{slug(name)}_{stem}.png"
            render_points_png(
                query_png,
                coords,
                similarity_colors(sim),
                viewpoints=viewpoints,
                point_size=cfg.pictures.point_size,
                dpi=cfg.pictures.dpi,
                title=f'"{name}" similarity, {stem}: error {report["localisation_error_m"][name]:.3f} m',
                markers={
                    "found": torch.tensor(report["located_at"][name]),
                    "true": positions[scene.scene_id][actor],
                },
            )
            if logger is not None:
                logger.log_image(f"maps/{query_png.stem}", query_png, step=scene.scene_id)
    timings["pictures_s"] = time.perf_counter() - t

    # ----------------------------------------------------------------------------------------- #
    # Summary
    # ----------------------------------------------------------------------------------------- #
    timings["render_ms_per_view_median"] = 1000 * float(render_seconds.median())
    timings["render_ms_per_view_mean"] = 1000 * float(render_seconds.mean())
    timings["total_s"] = time.perf_counter() - start
    summary = {
        "config": OmegaConf.to_container(cfg, resolve=True),
        "encoder": encoder.name,
        "embed_dim": encoder.embed_dim,
        "queries": "text: the objects' names" if uses_text(cfg) else EXEMPLAR_SOURCE,
        "grid": plan.grid_config.to_dict(),
        "decoder_file": cfg.output.decoder_file,
        "decoder_fingerprint": fingerprint,
        "decoder_loaded": bool(cfg.decoder.load),
        "maps": {r["scene_id"]: r["map_file"] for r in scene_reports},
        "scenes": scene_reports,
        "timings": timings,
    }
    write_json(cfg.output.summary_file, summary)
    if logger is not None:
        logger.log_metrics({f"time/{k}": v for k, v in timings.items()}, step=0)
        logger.finish()
    print(format_table(rows))
    print(format_table([{"timing": k, "value": v} for k, v in timings.items()]))
    print(f"maps, decoder, summary and pictures in {Path.cwd()}")


if __name__ == "__main__":
    main()
