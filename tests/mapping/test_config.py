"""sbp_rl.mapping.config: the ``mapping`` group of the policy recipes -> grid, decoder, map files."""

from __future__ import annotations

import pytest
import torch
from omegaconf import OmegaConf

from sbp_rl.errors import ConfigError
from sbp_rl.mapping.config import (
    encoder_identity,
    grid_config,
    make_decoder,
    make_patch_encoder,
    map_expect,
)
from sbp_rl.mapping.decoder_file import save_decoder
from sbp_rl.mapping.map_file import save_map
from sbp_rl.mapping.map_set import MapSet
from sbp_rl.modules.latent_map.decoder import LatentDecoder
from sbp_rl.modules.latent_map.hash_grid import HashGridMap


def mapping(tmp_path, **decoder):
    return OmegaConf.create(
        {
            "map_dir": str(tmp_path / "maps"),
            "map_file": "{split}/scene_{scene_id:03d}.pt",
            "grid": {
                "bounds_min": [-0.4, -0.5, 0.0],
                "bounds_max": [0.4, 0.5, 0.4],
                "resolutions": [0.2, 0.1],
                "features_per_level": 4,
                "hashed": False,
                "table_size": None,
            },
            "encoder": {"type": "oracle"},
            "decoder": {"path": None, "seed": 0, "hidden_dim": 16, "num_layers": 2, **decoder},
        }
    )


def test_grid_config_and_errors(tmp_path):
    m = mapping(tmp_path)
    grid = grid_config(m)
    assert grid.resolutions == (0.2, 0.1) and grid.features_per_level == 4 and not grid.hashed
    assert grid_config(OmegaConf.to_container(m)) == grid  # a plain dict works too
    m.grid.bounds_min = [0.0, 0.0]
    with pytest.raises(ConfigError, match="mapping.grid: bounds_min must be 3 finite numbers"):
        grid_config(m)


def test_encoder_identity_names_the_oracle_or_the_backbone_and_nothing_else(tmp_path):
    name, dim = encoder_identity(mapping(tmp_path))
    assert name.startswith("oracle-semantic/") and dim > 0
    m = mapping(tmp_path)
    m.encoder.type = "efficientnet_lite0"
    m.encoder.strides = [16, 32]
    assert encoder_identity(m) == ("efficientnet-lite0/s16+s32", 432)
    m.encoder.type = "dinov2"  # needs weights from a local file: not a config choice
    with pytest.raises(
        ConfigError,
        match=r"mapping.encoder: .*one of \['oracle', 'efficientnet_lite0'\], got 'dinov2'",
    ):
        encoder_identity(m)


def test_a_recorded_encoder_group_rebuilds_its_oracle_with_its_own_renames():
    """summary.json's ``config.encoder`` of a build gives back the encoder of its maps: the
    group's ``rename`` applies unless one is passed (the names decide what the oracle embeds)."""
    from types import SimpleNamespace as Obj

    ids = {16: Obj(name="table-workspace"), 18: Obj(name="cube"), 19: Obj(name="basket")}
    group = {"type": "oracle", "rename": {"cube": "red cube", "basket": ""}}
    assert make_patch_encoder(group, ids).id_to_name == {16: "table-workspace", 18: "red cube"}
    assert make_patch_encoder(group, ids, {}).id_to_name == {
        16: "table-workspace",
        18: "cube",
        19: "basket",
    }
    with pytest.raises(ConfigError, match="needs the env's segmentation ids"):
        make_patch_encoder(group)


def test_make_decoder_seeded_frozen_and_from_file(tmp_path):
    m = mapping(tmp_path)
    state = torch.random.get_rng_state()
    a, b = make_decoder(m), make_decoder(m)
    assert torch.equal(torch.random.get_rng_state(), state)  # the global RNG is left alone
    assert a.fingerprint() == b.fingerprint() and not a.training
    assert not any(p.requires_grad for p in a.parameters())
    assert (a.in_dim, a.out_dim) == (8, encoder_identity(m)[1])
    assert make_decoder(mapping(tmp_path, seed=1)).fingerprint() != a.fingerprint()

    name, dim = encoder_identity(m)
    other = LatentDecoder(8, dim, hidden_dim=12)
    save_decoder(tmp_path / "dec.pt", other, encoder_name=name)
    loaded = make_decoder(mapping(tmp_path, path=str(tmp_path / "dec.pt")))
    assert loaded.fingerprint() == other.fingerprint() and not loaded.training
    save_decoder(tmp_path / "foreign.pt", other, encoder_name="dinov2_vits14")
    with pytest.raises(ConfigError, match="mapping.decoder.path: .*encoder_name"):
        make_decoder(mapping(tmp_path, path=str(tmp_path / "foreign.pt")))
    with pytest.raises(ConfigError, match="mapping.decoder.path: no decoder file"):
        make_decoder(mapping(tmp_path, path=str(tmp_path / "none.pt")))


def test_map_file_names(tmp_path):
    maps = MapSet.from_config(mapping(tmp_path))
    assert maps.name("ood", 7) == "ood/scene_007.pt"
    assert maps.name(None, None) == "train/scene_000.pt"
    assert maps.path("train", 12) == tmp_path / "maps" / "train" / "scene_012.pt"
    assert MapSet(None).name("train", 1) == "train/scene_001.pt"
    with pytest.raises(ConfigError, match="mapping.map_dir is not set"):
        MapSet(None).path("train", 1)
    with pytest.raises(ConfigError, match="mapping.map_file must be a pattern"):
        MapSet(tmp_path, "{split}/{scene}.pt")


def test_check_map_files(tmp_path):
    m = mapping(tmp_path)
    maps = MapSet.from_config(m)
    decoder = make_decoder(m)
    name, dim = encoder_identity(m)
    grid = HashGridMap.from_config(grid_config(m), num_maps=1)
    grid.mark_observed(torch.tensor([[0.0, 0.0, 0.1]]))
    for path in maps.paths("train", range(2)).values():
        save_map(path, grid, encoder_name=name, embed_dim=dim, decoder=decoder)
    expect = map_expect(m, decoder)
    assert maps.check("train", [0, 1], expect) == maps.paths("train", [0, 1])
    with pytest.raises(ConfigError, match=r"scene_002\.pt.*scene_004\.pt'? \(3 of 5 scenes"):
        maps.check("train", range(5), expect)
    with pytest.raises(ConfigError, match=r"and 1 more \(4 of 4 scenes of split 'ood'"):
        maps.check("ood", range(4), expect)
    other = make_decoder(mapping(tmp_path, seed=5))
    with pytest.raises(ConfigError, match="decoder_fingerprint"):
        maps.check("train", [0, 1], map_expect(m, other))
