import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential

from sbp_rl.modules.policy.fusion import GatedMapFusion


def _td(batch=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "image_features": torch.randn(batch, 6, generator=g),
            "proprio": torch.randn(batch, 3, generator=g),
            "task_embedding": torch.randn(batch, 2, generator=g),
            "map_token": torch.randn(batch, 5, generator=g),
        },
        [batch],
    )


def test_concatenation_order_and_initial_gate():
    fusion = GatedMapFusion(5, [6, 3, 2])
    td = _td()
    h = fusion(td.clone())["embedding"]
    assert h.shape == (4, 16) and fusion.out_dim == fusion.get_out_dim() == 16
    torch.testing.assert_close(h[:, :6], td["image_features"])
    torch.testing.assert_close(h[:, 6:9], td["proprio"])
    torch.testing.assert_close(h[:, 9:11], td["task_embedding"])
    torch.testing.assert_close(h[:, 11:], torch.sigmoid(torch.tensor(-4.0)) * td["map_token"])
    assert abs(fusion.gate[0].item() - 0.018) < 1e-3
    assert fusion.in_keys == ["image_features", "proprio", "task_embedding", "map_token"]


def test_gate_gradient_flows_to_gate_and_token():
    fusion = GatedMapFusion(5, [6, 3, 2])
    td = _td()
    td["map_token"].requires_grad_(True)
    fusion(td)["embedding"].sum().backward()
    assert fusion.gate_logit.grad is not None and fusion.gate_logit.grad.abs().sum() > 0
    torch.testing.assert_close(td["map_token"].grad, fusion.gate.detach().expand(4, 5).contiguous())


def test_zero_token_mode_ignores_the_map():
    stage1 = GatedMapFusion(5, [6, 3, 2], zero_token=True)
    assert "map_token" not in stage1.in_keys
    td = _td()
    h = stage1(td.clone())["embedding"]
    assert h.shape == (4, 16) and h[:, 11:].abs().sum() == 0
    other = td.clone()
    other["map_token"] = torch.full((4, 5), 1e6)
    torch.testing.assert_close(stage1(other)["embedding"], h)
    torch.testing.assert_close(stage1(td.exclude("map_token"))["embedding"], h)


def test_stage1_policy_needs_no_map_compute():
    """In stage 1 the map module is left out: the sequence neither reads nor needs map keys."""
    calls = []

    def map_token(latent):
        calls.append(1)
        return latent.sum(-2)

    stage1 = GatedMapFusion(5, [6, 3, 2], zero_token=True)
    seq = TensorDictSequential(
        TensorDictModule(lambda x: x * 2, ["image_features"], ["image_features"]), stage1
    )
    assert not any("map" in str(k) for k in seq.in_keys)
    td = _td().exclude("map_token")
    assert seq(td)["embedding"].shape == (4, 16) and not calls
    stage2 = GatedMapFusion(5, [6, 3, 2])
    stage2.load_state_dict(stage1.state_dict())  # same parameters in both modes
    seq2 = TensorDictSequential(
        TensorDictModule(map_token, [("map", "latent")], ["map_token"]), stage2
    )
    td2 = _td().exclude("map_token")
    td2["map", "latent"] = torch.randn(4, 7, 5)
    assert seq2(td2)["embedding"].shape == (4, 16) and calls == [1]


def test_custom_keys_and_errors():
    fusion = GatedMapFusion(
        5, [6], feature_keys=[("obs", "img")], token_key=("m", "tok"), out_key="h"
    )
    td = TensorDict({"obs": {"img": torch.randn(2, 6)}, "m": {"tok": torch.ones(2, 5)}}, [2])
    assert fusion(td)["h"].shape == (2, 11)
    with pytest.raises(ValueError, match="one size per feature key"):
        GatedMapFusion(5, [6, 3])
    with pytest.raises(ValueError, match="'proprio' must have last dimension 4"):
        GatedMapFusion(5, [6, 4, 2])(_td())
    with pytest.raises(ValueError, match="'map_token' must have last dimension 7"):
        GatedMapFusion(7, [6, 3, 2])(_td())
