"""What the recipes share, as a library: the evaluation loop and random baseline
(:mod:`~sbp_rl.train.evaluation`), ``eval.json`` with its metrics and method names
(:mod:`~sbp_rl.train.eval_files`), and model pieces built from config groups
(:mod:`~sbp_rl.train.models`).

Each takes a composed Hydra config's groups (``cfg.mapping``, ``cfg.model.map_token``, ...) or
plain values, so a recipe's ``utils.py`` keeps only what is its own.
"""
