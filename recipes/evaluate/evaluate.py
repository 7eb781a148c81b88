"""Paper-style tables from finished runs: Table I (BC methods) and Table II (RL methods).

For every run (a run dir, its eval.json, a checkpoint or a checkpoint folder), read its eval.json,
or, with ``reevaluate=true`` or when it has none, evaluate its newest checkpoint with the recipe's
eval-only mode in a subprocess (``python recipes/<ppo|bc>/<ppo|bc>.py eval.checkpoint=...``). Runs
that share a method and a task (seeds) give mean ± std. Prints the markdown tables and writes
``tables.md``, ``results.json``, a bar chart (SR and ER per method per task, ID vs OOD) and the
learning curves (training reward or loss, SR and ER against frames or steps, each method's mean
over its runs with their range shaded, from the runs' CSV logs) into the run dir.

    python recipes/evaluate/evaluate.py 'runs=[runs/stage1,runs/stage2]'
    python recipes/evaluate/evaluate.py 'glob=runs/*' reevaluate=true
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from sbp_rl.train.schemas import register_schemas

register_schemas()  # the config's types: defaults: [evaluate_schema] in config.yaml


@hydra.main(config_path="", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from pathlib import Path

    from hydra.utils import get_original_cwd
    from omegaconf import OmegaConf
    from utils import EvaluateError, expand_runs, locate, reevaluate, run_config, write_text

    from sbp_rl.curves import collect_curves, curve_panels, plot_curves
    from sbp_rl.runs import write_json
    from sbp_rl.train.eval_files import read_eval_json
    from sbp_rl.train.tables import aggregate, format_tables, plot_bars, results_payload

    base = Path(get_original_cwd())
    out = Path.cwd()
    runs = OmegaConf.to_container(cfg.runs, resolve=True)  # a list: the schema's type
    tasks = list(cfg.tasks) if cfg.tasks is not None else None
    overrides = [str(o) for o in cfg.eval_overrides]

    # Every path and every existing eval.json is checked before any evaluation runs.
    located = [locate(spec) for spec in expand_runs(runs, cfg.glob, base)]
    again = [bool(cfg.reevaluate) or loc.eval_json is None for loc in located]
    for loc, redo in zip(located, again, strict=True):
        if redo:
            if loc.checkpoint is None:
                raise EvaluateError(
                    f"{loc.spec.label}: {str(loc.spec.path)!r} has neither an eval.json nor a "
                    "checkpoint to evaluate"
                )
        else:
            read_eval_json(
                loc.eval_json, method=loc.spec.method, task=loc.spec.task, config=run_config(loc)
            )

    results = []
    for i, (loc, redo) in enumerate(zip(located, again, strict=True)):
        source = loc.eval_json
        if redo:
            name = loc.run_dir.name if loc.run_dir is not None else loc.checkpoint.stem
            target = out / "reevaluated" / f"{i:02d}_{name}"
            print(f"evaluating {loc.checkpoint} -> {target}", flush=True)
            source = reevaluate(loc, target, overrides, cfg.python, cwd=base)
        results.append(
            read_eval_json(
                source, method=loc.spec.method, task=loc.spec.task, config=run_config(loc)
            )
        )

    cells = aggregate(results, cfg.metrics.sr)
    tables = format_tables(cells, tasks, cfg.decimals)
    write_text(out / cfg.output.tables, tables)
    write_json(out / cfg.output.results, results_payload(results, cells, again))
    plot_bars(cells, out / cfg.output.figure, tasks, cfg.output.dpi)
    curves, recipes = collect_curves([loc.run_dir for loc in located], results, cfg.metrics.sr)
    curves_line = "curves: none (no run has CSV logs)"
    if curves:
        panels, xlabel = curve_panels(recipes)
        scale = {"sr_id": 100.0, "sr_ood": 100.0}
        path = out / cfg.output.curves
        plot_curves(curves, path, panels, xlabel, scale, columns=3, dpi=cfg.output.dpi)
        curves_line = f"curves: {path}"
    print(tables)
    print(
        f"tables: {out / cfg.output.tables}\nresults: {out / cfg.output.results}\n"
        f"figure: {out / cfg.output.figure}\n{curves_line}"
    )


if __name__ == "__main__":
    main()
