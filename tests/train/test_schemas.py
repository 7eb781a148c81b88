"""The recipes' typed schemas: each config.yaml matches its schema, and a value of the wrong type,
an unknown key or a missing one fails when the config is composed, naming the key."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from sbp_rl.train.schemas import SCHEMAS

RECIPES = Path(__file__).resolve().parents[2] / "recipes"


def composed(recipe: str, *overrides: str, name: str = "config"):
    with initialize_config_dir(str(RECIPES / recipe), version_base="1.3"):
        return compose(name, overrides=list(overrides))


@pytest.mark.parametrize("recipe", sorted(SCHEMAS))
def test_every_key_of_each_recipe_config_is_typed_and_set(recipe):
    cfg = composed(recipe)
    assert OmegaConf.missing_keys(cfg) == set()  # the YAML sets every key of the schema
    assert OmegaConf.get_type(cfg) is SCHEMAS[recipe]  # and starts from it


def test_presets_and_study_configs_compose():
    assert composed("bc", "preset=cpu").model.act.d_model == 96
    assert composed("quickstart", name="rl_study").seeds == [0, 1, 2]


@pytest.mark.parametrize(
    ("recipe", "override", "key"),
    [
        ("ppo", "loss.gamma=high", "loss.gamma"),
        ("ppo", "collector.total_frames=abc", "collector.total_frames"),
        ("ppo", "model.map_token.normalize=maybe", "model.map_token.normalize"),
        ("ppo", "eval.seeds=[a,b]", "eval.seeds"),
        ("bc", "optim.lr=abc", "optim.lr"),
        ("build_maps", "scan.num_views=many", "scan.num_views"),
        ("collect_demos", "episodes.num_episodes=1.5", "episodes.num_episodes"),
        ("evaluate", "decimals=two", "decimals"),
        ("quickstart", "ppo.stage2_frames=lots", "ppo.stage2_frames"),
    ],
)
def test_a_value_of_the_wrong_type_fails_at_composition_naming_the_key(recipe, override, key):
    with pytest.raises(ConfigCompositionException) as err:
        composed(recipe, override)
    cause = str(err.value.__cause__)
    assert f"full_key: {key}" in cause, cause


def test_unknown_keys_fail_and_nullable_keys_take_null_or_values():
    with pytest.raises(ConfigCompositionException, match="loss.gama"):
        composed("ppo", "loss.gama=0.9")
    cfg = composed(
        "ppo",
        "env.max_episode_steps=50",
        "model.map_token.centroid_lattice={spacing:0.02,heights:[0.06]}",
        "model.map_token.centroid_origin=extra/tcp_pose",
        "+env.kwargs.scene_id=3",  # env.kwargs takes any task keyword
    )
    assert cfg.env.max_episode_steps == 50 and cfg.env.kwargs.scene_id == 3
    assert cfg.model.map_token.centroid_lattice.heights == [0.06]
    assert composed("ppo", "env.max_episode_steps=null").env.max_episode_steps is None
    # integers where floats are typed: taken in a flat list, and in build_maps' pairs
    assert composed("build_maps", "scan.elevation_deg=[30,65]").scan.elevation_deg == [30.0, 65.0]
    assert composed("build_maps", "pictures.viewpoints=[[40,-60]]").pictures.viewpoints[0][0] == 40


def test_schemas_hold_types_only():
    """Every field is MISSING or a group: the values live in config.yaml alone."""

    def fields(schema, prefix=""):
        for f in dataclasses.fields(schema):
            if dataclasses.is_dataclass(f.type if isinstance(f.type, type) else None):
                yield from fields(f.type, prefix + f.name + ".")
            elif f.default_factory is not dataclasses.MISSING:
                yield from fields(type(f.default_factory()), prefix + f.name + ".")
            else:
                yield prefix + f.name, f.default

    for recipe, schema in SCHEMAS.items():
        valued = [key for key, default in fields(schema) if default != "???"]
        assert valued == [], (recipe, valued)
