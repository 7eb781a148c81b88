"""What a policy is made of: the map token (``map_token``, ``map_bank``), fusion (``fusion``),
input normalisation (``input_norm``), task embeddings (``task_embedding``), PPO's actor and critic
(``ppo_heads``) and ACT (``act``)."""
