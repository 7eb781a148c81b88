"""The latent map ``m = (F_psi, D_theta)``: the voxel grid of latents, its decoder, their optimiser.

``grid_config`` (the geometry), ``sparse_map`` (a map's observed rows, as files hold them),
``hash_grid`` (:class:`HashGridMap`), ``decoder`` (:class:`LatentDecoder`), ``row_adam``
(:class:`RowSparseAdam`) and ``lattice_readout`` (the map read between its vertices). None of
them imports torchrl, so the offline pipeline stays light.
"""
