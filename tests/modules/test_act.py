import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from sbp_rl.modules.policy.act import ACTPolicy, TemporalEnsemble, chunk_step_weights
from sbp_rl.objectives import ACTLoss

H, A = 16, 3
DIMS = {"image_features": 6, "proprio": 4, "task_embedding": 2, "map_token": 5}


def _policy(**kw):
    torch.manual_seed(0)
    kw = {
        "d_model": 16,
        "num_heads": 2,
        "dim_feedforward": 32,
        "dropout": 0.0,
        **kw,
    }
    return ACTPolicy(list(DIMS.values()), A, **kw)


def _data(batch=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    td = TensorDict({k: torch.randn(batch, d, generator=g) for k, d in DIMS.items()}, [batch])
    td["action_chunk"] = torch.randn(batch, H, A, generator=g)
    td["action_is_pad"] = torch.zeros(batch, H, dtype=torch.bool)
    return td


def test_policy_architecture_and_shapes():
    policy = _policy()
    assert len(policy.encoder.layers) == 4 and len(policy.decoder.layers) == 6
    assert policy.chunk_size == H
    assert policy.in_keys == list(DIMS)
    assert policy.out_keys == ["action_chunk", "action"]
    td = policy(_data().exclude("action_chunk"))
    assert td["action_chunk"].shape == (4, H, A)
    torch.testing.assert_close(td["action"], td["action_chunk"][:, 0])
    seq = policy.predict(*(v.expand(2, -1, -1) for v in _data().select(*DIMS).values()))
    assert seq.shape == (2, 4, H, A)
    with pytest.raises(ValueError, match="'image_features' must have last dimension 6"):
        policy.predict(*(torch.randn(2, 3) for _ in DIMS))


def test_each_token_matters():
    policy = _policy(num_encoder_layers=1, num_decoder_layers=1)
    td = _data()
    ref = policy.predict(*td.select(*DIMS).values())
    for key in DIMS:
        other = td.select(*DIMS).clone()
        other[key] = other[key] + 1.0
        assert not torch.allclose(policy.predict(*other.values()), ref)


def test_loss_weights_decay_exponentially():
    torch.testing.assert_close(chunk_step_weights(H, 0.3), torch.exp(-0.3 * torch.arange(H)))

    policy = TensorDictModule(
        lambda p: torch.zeros(p.shape[0], H, A), ["proprio"], ["action_chunk"]
    )
    loss = ACTLoss(policy, decay=0.3)

    def loss_with_error_at(step, pad_after=None):
        td = _data(batch=2)
        td["action_chunk"] = torch.zeros(2, H, A)
        td["action_chunk"][:, step] = 0.2  # smooth-L1 region: 0.5 * 0.2**2 per element
        if pad_after is not None:
            td["action_is_pad"][:, pad_after:] = True
        return loss(td)["loss_act"]

    w = torch.exp(-0.3 * torch.arange(H))
    for step in (0, 5, 15):
        torch.testing.assert_close(loss_with_error_at(step), 0.5 * 0.04 * w[step] / w.sum())
    ratio = loss_with_error_at(3) / loss_with_error_at(7)
    torch.testing.assert_close(ratio, torch.tensor(math.exp(0.3 * 4)))
    # Padded steps (beyond the episode end) are ignored, and the normaliser shrinks with them.
    torch.testing.assert_close(loss_with_error_at(10, pad_after=8), torch.tensor(0.0))
    torch.testing.assert_close(loss_with_error_at(2, pad_after=8), 0.5 * 0.04 * w[2] / w[:8].sum())


def test_loss_masks_padding_and_trains_the_policy():
    policy = _policy(num_encoder_layers=1, num_decoder_layers=1)
    loss = ACTLoss(policy, decay=0.3)
    assert loss.in_keys[:2] == ["action_chunk", "action_is_pad"]
    td = _data()
    td["action_is_pad"][:, 10:] = True
    ref = loss(td)["loss_act"]
    junk = td.clone()
    junk["action_chunk"][:, 10:] = 1e6
    torch.testing.assert_close(loss(junk)["loss_act"], ref)
    ref.backward()
    grads = [p.grad for p in policy.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    td["action_is_pad"][:] = True
    assert loss(td)["loss_act"] == 0
    loss.set_keys(action="chunk", pad_mask="pad")
    assert loss.in_keys[:2] == ["chunk", "pad"]


def test_loss_errors():
    wrong = TensorDictModule(lambda p: torch.zeros(p.shape[0], 4, A), ["proprio"], ["action_chunk"])
    with pytest.raises(RuntimeError, match="prediction of shape"):
        ACTLoss(wrong)(_data())
    with pytest.raises(ValueError, match="action_is_pad"):
        td = _data()
        td["action_is_pad"] = torch.zeros(4, H + 1, dtype=torch.bool)
        ACTLoss(_policy(num_encoder_layers=1, num_decoder_layers=1))(td)


def _reference_ensemble(chunks, m, starts):
    """Brute force: for each step t, average chunk_{t'}[t - t'] over t' since the last reset."""
    out = []
    for t in range(len(chunks)):
        start = max(s for s in starts if s <= t)
        preds = [chunks[tp][t - tp] for tp in range(max(start, t - H + 1), t + 1)]  # oldest first
        w = torch.exp(-m * torch.arange(len(preds), dtype=torch.float64))
        out.append(sum(wi * p for wi, p in zip(w, preds, strict=True)) / w.sum())
    return torch.stack(out)


@pytest.mark.parametrize("m", [0.0, 0.01, 0.5])
def test_temporal_ensemble_matches_brute_force(m):
    g = torch.Generator().manual_seed(0)
    chunks = torch.randn(40, 2, H, A, generator=g, dtype=torch.float64)
    ens = TemporalEnsemble(m)
    reset_at = {0: None, 25: torch.tensor([False, True])}
    got = []
    for t in range(40):
        got.append(ens(chunks[t], is_init=reset_at.get(t)))
    got = torch.stack(got)
    torch.testing.assert_close(got[:, 0], _reference_ensemble(chunks[:, 0], m, [0]))
    torch.testing.assert_close(got[:, 1], _reference_ensemble(chunks[:, 1], m, [0, 25]))
    ens.reset()
    torch.testing.assert_close(ens(chunks[0]), chunks[0][:, 0])


def _seq_policy(rope=True, with_proprio=True, **kw):
    """Patch tokens (a masked sequence, positioned with ``rope``), then optionally proprio."""
    torch.manual_seed(0)
    kw = {
        "sequence_keys": ["patches"],
        "mask_keys": {"patches": "valid"},
        "position_keys": {"patches": "xyz"} if rope else None,
        "chunk_size": 4,
        "d_model": 24,
        "num_heads": 2,
        "num_encoder_layers": 2,
        "num_decoder_layers": 1,
        "dim_feedforward": 32,
        "dropout": 0.0,
        **kw,
    }
    if with_proprio:
        return ACTPolicy([5, 4], A, token_keys=["patches", "proprio"], **kw)
    return ACTPolicy([5], A, token_keys=["patches"], **kw)


def _seq_data(batch=3, n=6):
    g = torch.Generator().manual_seed(1)
    valid = torch.ones(batch, n, dtype=torch.bool)
    valid[0, 4:] = False
    return TensorDict(
        {
            "patches": torch.randn(batch, n, 5, generator=g),
            "xyz": torch.rand(batch, n, 3, generator=g),
            "valid": valid,
            "proprio": torch.randn(batch, 4, generator=g),
        },
        [batch],
    )


def test_sequence_tokens_with_masks_and_rope():
    policy = _seq_policy()
    assert policy.in_keys == ["patches", "proprio", "valid", "xyz"]
    assert len(policy.encoder.layers) == 2
    td = _seq_data()
    ref = policy(td.clone())["action_chunk"]
    assert ref.shape == (3, 4, A)
    # masked tokens are ignored, whatever they hold (features and positions)
    junk = td.clone()
    junk["patches"][0, 4:] = 1e4
    junk["xyz"][0, 4:] = -50.0
    torch.testing.assert_close(policy(junk)["action_chunk"], ref)
    # a different number of tokens per call works
    assert policy(_seq_data(n=9))["action_chunk"].shape == (3, 4, A)
    # positions matter
    moved = td.clone()
    moved["xyz"][1, 0] += 0.5
    out = policy(moved)["action_chunk"]
    torch.testing.assert_close(out[0], ref[0])
    assert not torch.allclose(out[1], ref[1])
    # extra leading dims are batch dims, and an unbatched sample [N, E] works too (one env)
    stacked = td.unsqueeze(0).expand(2, 3).clone()
    torch.testing.assert_close(policy(stacked)["action_chunk"][1], ref)
    torch.testing.assert_close(policy(td[1].clone())["action_chunk"], ref[1])


def test_rope_policy_of_positioned_tokens_only_is_translation_invariant():
    policy = _seq_policy(
        with_proprio=False, mask_keys=None, d_model=12, dim_feedforward=16, dtype=torch.float64
    )
    td = _seq_data().exclude("valid").apply(lambda x: x.double() if x.is_floating_point() else x)
    ref = policy(td.clone())["action_chunk"]
    td["xyz"] = td["xyz"] + torch.tensor([1.0, -2.0, 0.3], dtype=torch.float64)
    torch.testing.assert_close(policy(td)["action_chunk"], ref)


def test_sequence_without_rope_and_errors():
    policy = _seq_policy(rope=False)
    assert isinstance(policy.encoder, torch.nn.TransformerEncoder)
    td = _seq_data()
    ref = policy(td.clone())["action_chunk"]
    junk = td.clone()
    junk["patches"][0, 4:] = 1e4
    torch.testing.assert_close(policy(junk)["action_chunk"], ref)
    with pytest.raises(ValueError, match=r"'patches' must have last dimension 5 \(\[..., N, E\]\)"):
        policy.predict(torch.randn(5), torch.randn(4))
    with pytest.raises(ValueError, match="leading dimensions"):
        policy.predict(torch.randn(3, 5), torch.randn(3, 4))  # 3 tokens of one sample, 3 samples
    with pytest.raises(ValueError, match="multiple of 6"):
        ACTPolicy(
            [5],
            A,
            token_keys=["p"],
            sequence_keys=["p"],
            position_keys={"p": "x"},
            d_model=16,
            num_heads=2,
        )
    with pytest.raises(ValueError, match="must be sequence_keys"):
        ACTPolicy([5], A, token_keys=["p"], position_keys={"p": "x"}, d_model=12, num_heads=2)
    with pytest.raises(ValueError, match="positions of"):
        _seq_policy().predict(td["patches"], td["proprio"])
