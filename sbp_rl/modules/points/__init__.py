"""Networks over point sets: PointNet (``pointnet``, with the point-set type), Point Transformer
(``point_transformer``), positional encodings (``encoding``), attention pooling
(``attention_pool``), 3D RoPE (``rope3d``) and point features kept in a low-rank basis
(``low_rank``)."""
