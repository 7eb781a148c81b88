import math

import pytest
import torch
import torch.nn.functional as F

from sbp_rl.mapping import MappingDataset, fit_maps, reconstruction_cosine
from sbp_rl.modules.latent_map.decoder import LatentDecoder
from sbp_rl.modules.latent_map.hash_grid import HashGridMap

LO, HI = (0.0, 0.0, 0.0), (1.0, 1.0, 0.25)
RES = (0.2, 0.1, 0.05)
C, K, NUM_CLASSES = 4, 16, 4
FIT = {"steps": 100, "batch_size": 512, "lr": 3e-2, "decoder_lr": 5e-3}
CLASSES = F.normalize(
    torch.randn(NUM_CLASSES + 1, K, generator=torch.Generator().manual_seed(7)), dim=-1
)


def scene_points(scene: int, n: int, sample_seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A synthetic scene: a floor and 3 objects of shared classes; y blends their embeddings smoothly.

    The objects depend on ``scene`` only, the sampled points on ``sample_seed``.
    """
    g = torch.Generator().manual_seed(scene)
    centres = torch.cat([0.15 + 0.7 * torch.rand(3, 2, generator=g), torch.full((3, 1), 0.08)], 1)
    labels = torch.randint(1, NUM_CLASSES + 1, (3,), generator=g)
    h = torch.Generator().manual_seed(1000 * scene + sample_seed)
    floor = torch.cat([torch.rand(n // 2, 2, generator=h), torch.zeros(n // 2, 1)], 1)
    near = centres[torch.randint(3, (n - n // 2,), generator=h)]
    blobs = near + 0.08 * torch.randn(n - n // 2, 3, generator=h)
    x = torch.cat([floor, blobs.clamp(torch.tensor(LO), torch.tensor(HI))])
    w = torch.exp(-((x[:, None] - centres[None]) ** 2).sum(-1) / 0.06**2)  # [n, 3]
    return x, F.normalize(CLASSES[0] * 0.3 + w @ CLASSES[labels], dim=-1)


def dataset(scenes: list[int], n: int, sample_seed: int = 0) -> MappingDataset:
    """Rows of ``scenes`` (map slot = position in the list); ``sample_seed`` 1 gives held-out rows."""
    parts = []
    for slot, scene in enumerate(scenes):
        x, y = scene_points(scene, n, sample_seed)
        parts.append(
            MappingDataset(
                points=x,
                targets=y,
                scene_ids=torch.full((n,), slot, dtype=torch.long),
                view_ids=torch.full((n,), sample_seed, dtype=torch.long),
                batch_size=[n],
            )
        )
    return torch.cat(parts)


def held_out(scenes: list[int], n: int) -> MappingDataset:
    return dataset(scenes, n, sample_seed=1)


@pytest.fixture(autouse=True)
def one_thread():
    """Small steps: one thread avoids OpenMP stalls on a shared 2-core machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def make(num_maps: int, seed: int = 0) -> tuple[HashGridMap, LatentDecoder]:
    torch.manual_seed(seed)
    return HashGridMap(LO, HI, RES, C, num_maps=num_maps), LatentDecoder(
        len(RES) * C, K, hidden_dim=32
    )


def test_fit_reaches_high_cosine_on_held_out_points():
    grid, decoder = make(1)
    train, held = dataset([0], 1500), held_out([0], 400)
    assert float(reconstruction_cosine(grid, decoder, held)[0]) < 0.5  # before fitting
    result = fit_maps(grid, decoder, train, **FIT, generator=torch.Generator().manual_seed(0))
    assert len(result.losses) == FIT["steps"] and result.num_points == [1500]
    assert result.losses[-1] < 0.2 * result.losses[0]
    cos = reconstruction_cosine(grid, decoder, held)
    assert cos.shape == (1,) and cos.dtype == torch.float64
    assert float(cos[0]) > 0.9


def test_pretrain_then_frozen_decoder_fit_of_a_new_scene():
    grid, decoder = make(3)
    fit_maps(
        grid,
        decoder,
        dataset([1, 2, 3], 1500),
        **{**FIT, "batch_size": 3 * FIT["batch_size"]},
        generator=torch.Generator().manual_seed(0),
    )
    pre_cos = reconstruction_cosine(grid, decoder, held_out([1, 2, 3], 400))
    assert (pre_cos > 0.9).all(), pre_cos

    weights = {k: v.clone() for k, v in decoder.state_dict().items()}
    fingerprint = decoder.fingerprint()
    decoder.eval()
    new = HashGridMap(LO, HI, RES, C, num_maps=1)
    before = new.table.detach().clone()
    result = fit_maps(
        new,
        decoder,
        dataset([4], 1500),
        steps=FIT["steps"],
        batch_size=FIT["batch_size"],
        lr=FIT["lr"],
        train_decoder=False,
        decoder_lr=1.0,  # would wreck the decoder if it were stepped
        generator=torch.Generator().manual_seed(1),
    )
    assert decoder.fingerprint() == fingerprint
    for k, v in decoder.state_dict().items():
        assert torch.equal(v, weights[k])
    assert all(p.requires_grad for p in decoder.parameters()) and not decoder.training
    assert not torch.equal(new.table.detach(), before)  # the new map did learn
    assert result.losses[-1] < 0.2 * result.losses[0]
    assert float(reconstruction_cosine(new, decoder, held_out([4], 400))[0]) > 0.9


def test_fit_marks_exactly_the_training_points_and_leaves_empty_maps_alone():
    grid, decoder = make(3)
    data = dataset([5, 6], 300)  # maps 0 and 1; map 2 gets no points
    untouched = grid.table[2].detach().clone()
    fit_maps(grid, decoder, data, steps=5, batch_size=64)
    reference = HashGridMap(LO, HI, RES, C, num_maps=3)
    for m in range(2):
        reference.mark_observed(data.scene(m).points, map_ids=m)
    assert torch.equal(grid.observed, reference.observed)
    assert torch.equal(grid.table[2].detach(), untouched)
    assert grid.table.grad is None


def test_same_seed_same_maps():
    tables = []
    for _ in range(2):
        grid, decoder = make(2, seed=3)
        fit_maps(grid, decoder, dataset([7, 8], 400), steps=20, batch_size=256,
                 generator=torch.Generator().manual_seed(5))  # fmt: skip
        tables.append((grid.table.detach().clone(), decoder.fingerprint()))
    assert torch.equal(tables[0][0], tables[1][0]) and tables[0][1] == tables[1][1]


def test_reconstruction_cosine_matches_brute_force():
    grid, decoder = make(3)
    data = dataset([1, 2], 200)
    cos = reconstruction_cosine(grid, decoder, data, chunk=64)
    for m in range(2):
        part = data.scene(m)
        features, _ = grid(part.points, m)
        ref = F.cosine_similarity(decoder(features), part.targets, dim=-1).double().mean()
        torch.testing.assert_close(cos[m], ref.detach())
    assert math.isnan(float(cos[2]))


def test_bad_inputs_fail_clearly():
    grid, decoder = make(1)
    data = dataset([1, 2], 50)
    with pytest.raises(ValueError, match=r"scene_ids must index the grid's maps \[0, 1\)"):
        fit_maps(grid, decoder, data, steps=1)
    with pytest.raises(ValueError, match="decoder.in_dim"):
        fit_maps(grid, LatentDecoder(5, K), data.scene(0), steps=1)
    with pytest.raises(ValueError, match="embed_dim"):
        fit_maps(grid, LatentDecoder(len(RES) * C, K + 1), data.scene(0), steps=1)
    with pytest.raises(ValueError, match="no points"):
        fit_maps(grid, decoder, data[:0], steps=1)
