"""PatchEncoder interface and the oracle semantic encoder (segmentation -> name embeddings)."""

from types import SimpleNamespace

import pytest
import torch
from torch.testing import assert_close

from sbp_rl import geometry as G
from sbp_rl.modules.encoders.patch import OracleSemanticEncoder, PatchEncoder
from sbp_rl.modules.encoders.text import TextEncoder

NAMES = {16: "table", 17: "ground", 18: "cube"}


@pytest.fixture(scope="module")
def text():
    return TextEncoder().load()


def make(text, **kwargs):
    return OracleSemanticEncoder(NAMES, text_encoder=text, **kwargs)


def rgb_like(seg):
    return torch.zeros(*seg.shape[:-1], 3, dtype=torch.uint8)


def test_interface(text):
    enc = make(text)
    assert isinstance(enc, PatchEncoder) and enc.needs_segmentation
    assert enc.embed_dim == 384 and enc.name == "oracle-semantic/all-MiniLM-L6-v2"
    assert enc.patch_grid(128, 96) == (16, 12)
    with pytest.raises(TypeError):
        PatchEncoder()


def test_pixels_get_their_name_embedding(text):
    enc = make(text, patch_size=1)
    seg = torch.tensor([[16, 17, 18], [0, 5, 99]], dtype=torch.int16).reshape(2, 3, 1)
    y = enc(rgb_like(seg), seg)
    assert y.shape == (2, 3, 384) and y.dtype == torch.float32
    e = text.encode(["table", "ground", "cube", "background"])
    assert_close(y[0], e[:3])
    for col in range(3):  # id 0, an unnamed id, an id above max_id: all "background"
        assert_close(y[1, col], e[3])


@pytest.mark.parametrize("pooling", ["mean", "majority"])
def test_pixel_mask_leaves_pixels_out_of_their_patch(text, pooling):
    enc = make(text, patch_size=2, pooling=pooling)
    seg = torch.full((2, 2, 4, 4, 1), 16)
    seg[:, :, :2, :2] = 18  # top-left patch: cube, with one "robot" pixel (id 3) below
    seg[:, :, 1, 1] = 3
    seg[:, :, 2:, 2:] = 3  # bottom-right patch: all robot
    keep = seg[..., 0] != 3
    e = dict(zip(["cube", "background"], text.encode(["cube", "background"]), strict=True))
    masked = enc(rgb_like(seg), seg, keep)
    assert_close(masked[..., 0, 0, :], e["cube"].expand(2, 2, -1))
    # A patch with no kept pixel: zero (mean) or the unknown name (majority), never the robot.
    empty = torch.zeros(384) if pooling == "mean" else e["background"]
    assert_close(masked[..., 1, 1, :], empty.expand(2, 2, -1))
    whole = enc(rgb_like(seg), seg)
    if pooling == "mean":  # pooled over every pixel, the robot (unknown) pixel pulls it away
        assert (whole[..., 0, 0, :] @ e["cube"] < 0.99).all()
    assert_close(masked[..., 0, 1, :], whole[..., 0, 1, :])  # patches without it are unchanged
    assert_close(enc.encode(rgb_like(seg), seg, torch.tensor([3])), masked)
    with pytest.raises(ValueError, match="pixel_mask must be bool of shape"):
        enc(rgb_like(seg), seg, keep[0])
    with pytest.raises(ValueError, match="exclude_ids needs segmentation"):
        enc.encode(rgb_like(seg), None, torch.tensor([3]))


def test_mean_and_majority_pooling(text):
    seg = torch.full((4, 4, 1), 16)
    seg[:2, :2] = 18
    seg[1, 1] = 16  # top-left patch: 3 cube pixels, 1 table pixel
    seg[2:, 2:] = 17
    seg[3, 3] = 18
    seg[2, 3] = 18  # bottom-right patch: 2 ground, 2 cube -> a tie
    e = dict(
        zip(["table", "ground", "cube"], text.encode(["table", "ground", "cube"]), strict=True)
    )
    mean = make(text, patch_size=2)(rgb_like(seg), seg)
    assert_close(mean[0, 0], torch.nn.functional.normalize(3 * e["cube"] + e["table"], dim=0))
    assert_close(mean[0, 1], e["table"])
    assert_close(mean[1, 1].norm(), torch.tensor(1.0))
    major = make(text, patch_size=2, pooling="majority")(rgb_like(seg), seg)
    assert_close(major[0, 0], e["cube"])
    assert_close(major[1, 1], e["ground"])  # tie -> the lower id (17)


def test_language_query_finds_the_cube(text):
    seg = torch.full((1, 16, 16, 1), 16)
    seg[0, :8, :8] = 18
    seg[0, 8:, 8:] = 17
    y = make(text, patch_size=8)(rgb_like(seg), seg)[0]
    q = text.encode(["red cube"])[0]
    cube, table, ground = y[0, 0] @ q, y[0, 1] @ q, y[1, 1] @ q
    assert cube > table and cube > ground


def test_unknown_name_none_gives_zero(text):
    enc = make(text, patch_size=2, unknown_name=None)
    seg = torch.zeros(4, 4, 1, dtype=torch.long)
    seg[:2, :2] = 18
    seg[0, 0] = 0  # one unknown pixel among cube pixels: ignored
    y = enc(rgb_like(seg), seg)
    assert (y[1] == 0).all()
    assert_close(y[0, 0], text.encode(["cube"])[0])


def test_uneven_grid_matches_geometry(text):
    enc = make(text, patch_size=3, pooling="majority")
    seg = torch.randint(15, 20, (10, 11, 1))
    y = enc(rgb_like(seg), seg)
    grid = enc.patch_grid(10, 11)
    assert grid == (3, 3) and y.shape == (3, 3, 384)
    cells, real = G.gather_patches(seg[..., 0], grid)
    e = dict(zip(NAMES, text.encode(list(NAMES.values())), strict=True))
    for i in range(3):
        for j in range(3):
            ids = cells[i, j][real[i, j]]
            ids = torch.where(ids == 19, 15, ids)  # 15 and 19 are both unknown: one row
            best = torch.bincount(ids, minlength=20).argmax().item()  # ties: lowest id
            expected = text.encode(["background"])[0] if best == 15 else e[best]
            assert_close(y[i, j], expected)


def test_majority_counts_unknown_and_shared_names_together(text):
    names = {3: "robot", 4: "robot", 18: "cube"}
    enc = OracleSemanticEncoder(names, text_encoder=text, patch_size=3, pooling="majority")
    seg = torch.tensor([[18, 18, 18], [3, 3, 4], [4, 0, 0]]).reshape(3, 3, 1)
    assert_close(enc(rgb_like(seg), seg)[0, 0], text.encode(["robot"])[0])  # 4 robot > 3 cube
    seg = torch.tensor([[18, 18, 18], [0, 0, 7], [99, 3, 3]]).reshape(3, 3, 1)
    assert_close(enc(rgb_like(seg), seg)[0, 0], text.encode(["background"])[0])  # 4 unknown


def test_table_built_once_and_lazily(text, monkeypatch):
    enc = make(text, patch_size=2)
    assert enc.table.shape == (0, 384)  # nothing embedded at construction
    calls = []
    real = text.encode

    def spy(texts):
        calls.append(list(texts))
        return real(texts)

    monkeypatch.setattr(text, "encode", spy)
    seg = torch.full((2, 4, 4, 1), 18)
    enc(rgb_like(seg), seg)
    enc(rgb_like(seg), seg)
    assert len(calls) == 1
    assert enc.table.shape == (4, 384) and enc.row_of_id.shape == (18 + 2,)
    assert "table" not in enc.state_dict()


def test_leading_dims_and_dtype(text):
    enc = make(text, patch_size=2, dtype=torch.float64)
    seg = torch.randint(15, 19, (2, 3, 4, 6, 1), dtype=torch.int16)
    y = enc(rgb_like(seg), seg)
    assert y.shape == (2, 3, 2, 3, 384) and y.dtype == torch.float64
    assert_close(y[1, 2], enc(rgb_like(seg[1, 2]), seg[1, 2]))


def test_from_segmentation_id_map(text):
    id_map = {
        1: SimpleNamespace(name="panda_link0"),
        16: SimpleNamespace(name="table-workspace"),
        18: SimpleNamespace(name="cube"),
    }
    enc = OracleSemanticEncoder.from_segmentation_id_map(
        id_map, {"table-workspace": "table", "panda_link0": ""}, text_encoder=text
    )
    assert enc.id_to_name == {16: "table", 18: "cube"}


def test_errors(text):
    enc = make(text, patch_size=2)
    seg = torch.full((1, 4, 4, 1), 16)
    with pytest.raises(ValueError, match="needs segmentation"):
        enc(rgb_like(seg))
    with pytest.raises(ValueError, match=r"segmentation must have shape \[1, 4, 4, 1\]"):
        enc(rgb_like(seg), seg[..., 0])
    with pytest.raises(TypeError, match="integer ids"):
        enc(rgb_like(seg), seg.float())
    with pytest.raises(ValueError, match=r"rgb must have shape \[\.\.\., H, W, 3\]"):
        enc(rgb_like(seg)[..., :1], seg)
    with pytest.raises(ValueError, match="smaller than one patch"):
        enc(rgb_like(seg[:, :1]), seg[:, :1])
    with pytest.raises(ValueError, match="non-negative int ids"):
        OracleSemanticEncoder({-1: "x"}, text_encoder=text)
    with pytest.raises(ValueError, match="pooling"):
        OracleSemanticEncoder(NAMES, text_encoder=text, pooling="max")


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_cuda(text):
    enc = make(text, patch_size=2)
    seg = torch.randint(0, 20, (2, 8, 8, 1))
    cpu = enc(rgb_like(seg), seg)
    enc = enc.to("cuda")
    gpu = enc(rgb_like(seg).cuda(), seg.cuda())
    assert gpu.device.type == "cuda"
    assert_close(gpu.cpu(), cpu, atol=1e-5, rtol=0)
