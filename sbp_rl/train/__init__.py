"""What the recipes share, as a library: their configs' typed schemas
(:mod:`~sbp_rl.train.schemas`); the splits, scenes and map files a run reads
(:mod:`~sbp_rl.train.scene_maps`); PPO's env and policy (:mod:`~sbp_rl.train.ppo_env`,
:mod:`~sbp_rl.train.ppo_models`); BC's data, policy and data-parallel helpers
(:mod:`~sbp_rl.train.bc_data`, :mod:`~sbp_rl.train.bc_policy`, :mod:`~sbp_rl.train.distributed`);
collectors (:mod:`~sbp_rl.train.collectors`); the evaluation loop and random baseline
(:mod:`~sbp_rl.train.evaluation`); ``eval.json`` with its metrics and method names
(:mod:`~sbp_rl.train.eval_files`) and the tables of many runs (:mod:`~sbp_rl.train.tables`);
and the map-token encoder from config groups (:mod:`~sbp_rl.train.models`).

Each takes a composed Hydra config's groups (``cfg.mapping``, ``cfg.model.map_token``, ...) or
plain values, so a recipe's ``utils.py`` keeps only what is its own.
"""
