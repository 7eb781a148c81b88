"""What the recipes share, as a library: the evaluation loop and random baseline
(:mod:`~sbp_rl.train.evaluation`), scenes and splits of a run (:mod:`~sbp_rl.train.scenes`) and
the map-token factory (:mod:`~sbp_rl.train.map_token`).

Each takes a composed Hydra config's groups (``cfg.env``, ``cfg.mapping``, ...) or plain values,
so a recipe's ``utils.py`` keeps only what is its own.
"""
