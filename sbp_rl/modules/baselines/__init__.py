"""The paper's map-less 3D baselines: a point-cloud encoder (``point_cloud``) and uplifted image
patch tokens (``uplift``)."""
