"""A key the recipe does not declare fails before any work: Hydra's ``+key=value`` adds any key,
and ``+loss.gama=0.5`` would train with the default gamma."""

from __future__ import annotations

import pytest

from sbp_rl.errors import ConfigError
from sbp_rl.runs import check_known_keys
from sbp_rl.train.schemas import SCHEMAS
from tests.recipes.recipe_helpers import compose_config, load_utils


@pytest.mark.parametrize("recipe", sorted(SCHEMAS))
def test_every_recipe_config_declares_all_its_keys(recipe):
    check_known_keys(compose_config(recipe, []), recipe)


@pytest.mark.parametrize(
    "recipe, added, match",
    [
        ("ppo", "+loss.gama=0.5", r"unknown config key loss\.gama \(did you mean loss\.gamma\?\)"),
        ("ppo", "+gamma=0.5", r"unknown config key gamma$"),
        ("bc", "+optim.lr_decay=0.5", r"unknown config key optim\.lr_decay"),
        ("build_maps", "+fit.batchsize=8", r"fit\.batchsize \(did you mean fit\.batch_size\?\)"),
    ],
)
def test_an_added_key_the_recipe_does_not_declare_is_refused(recipe, added, match):
    with pytest.raises(ConfigError, match=match):
        load_utils(recipe).check_config(compose_config(recipe, [added]))


def test_free_form_groups_take_any_key():
    check_known_keys(compose_config("ppo", ["+env.kwargs.scene_ids=[1,2]"]), "ppo")
