# Paper-style result tables from finished runs of recipes/ppo and recipes/bc.
#   python recipes/evaluate/evaluate.py 'runs=[runs/stage1,runs/stage2]'
#   python recipes/evaluate/evaluate.py 'glob=runs/*' reevaluate=true "eval_overrides=['eval.random_baseline=true']"
#   python recipes/evaluate/evaluate.py 'runs=[{path: runs/a/checkpoints, method: Map-RL (online)}]'
# Writes tables.md, results.json, a bar chart and learning curves into its run dir, and prints the tables.

defaults:
  - evaluate_schema            # every key's type (sbp_rl/train/schemas.py)
  - _self_

runs: []                       # runs to tabulate: paths (run dir, its eval.json, a checkpoint file or a
                               # checkpoint folder) or {path, method?, task?, recipe?}; relative to the
                               # launch folder. method/task override the run's own (eval.json, else config)
glob: null                     # glob pattern of run dirs added to runs (e.g. runs/seed_*); null: none
reevaluate: false              # run the recipe's eval-only mode even when the run has an eval.json (a run
                               # without one is always re-evaluated from its newest checkpoint)
eval_overrides: []             # extra Hydra overrides of the eval-only calls (eval.*, logger.*, seed only),
                               # each quoted on the command line: "eval_overrides=['eval.seeds=[1,2]']"
python: null                   # interpreter of the eval-only subprocesses; null: the one running this

metrics:
  sr: success_once             # eval.json metric shown as SR: success_once or success_at_end
tasks: null                    # column order of the tasks (env ids); null: order of appearance
decimals: 2                    # decimals of ER (SR is shown in percent with one decimal)

output:
  tables: tables.md            # markdown tables (Table I: BC methods, Table II: RL methods)
  results: results.json        # every run read and every cell (values, mean, std, n)
  figure: bars.png             # bar chart: SR and ER per method per task, ID vs OOD
  curves: curves.png           # learning curves from the runs' CSV logs: training reward (PPO) or loss
                               # (BC), SR and ER per split, against frames or steps; mean over a
                               # method's runs (seeds), their range shaded
  dpi: 100                     # resolution of the bar chart

hydra:
  job:
    chdir: true                # run inside the run dir: the outputs above land there
  run:
    dir: outputs/evaluate/${now:%Y-%m-%d_%H-%M-%S}  # the run dir
