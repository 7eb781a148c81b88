"""DINOv2 / EVA-CLIP patch encoders: weight-loading errors always; shapes, patch geometry and
weight round trips on tiny random models of the same families when timm and open_clip import."""

import importlib.util
import sys

import pytest
import torch
from torch.testing import assert_close

from sbp_rl import geometry as G
from sbp_rl.modules.encoders import vit_patch as vit
from sbp_rl.modules.encoders._vision_import import import_module
from sbp_rl.modules.encoders.patch import PatchEncoder
from sbp_rl.modules.encoders.vit_patch import DINOv2PatchEncoder, EVACLIPPatchEncoder

TINY_DINO = {"depth": 1, "embed_dim": 48, "num_heads": 2}
TINY_EVA = {
    "embed_dim": 32,
    "vision_cfg": {
        "image_size": 224,
        "timm_model_name": "eva02_tiny_patch14_224",
        "timm_model_pretrained": False,
        "timm_pool": "token",
        "timm_proj": None,
    },
    "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 1},
}


def _vision(module):
    # pytest.importorskip cannot be used alone: with a torchvision whose C++ ops do not load,
    # importing timm raises RuntimeError, which the encoders' import helper handles.
    try:
        return vit._import_vision(module, "these tests")
    except ImportError as e:
        pytest.skip(f"{module} (the 'vision' extra) is not installed: {e}")


@pytest.fixture(scope="module")
def timm():
    return _vision("timm")


@pytest.fixture(scope="module")
def open_clip(timm):
    return _vision("open_clip")


@pytest.fixture(scope="module")
def eva(open_clip):
    return EVACLIPPatchEncoder(model_kwargs=TINY_EVA)


# ------------------------------------------------------------------ errors (always run)


@pytest.mark.parametrize(
    "cls,hint",
    [
        (DINOv2PatchEncoder, "hf download timm/vit_small_patch14_dinov2.lvd142m"),
        (EVACLIPPatchEncoder, "hf download timm/eva02_large_patch14_clip_224"),
    ],
)
def test_missing_weights_name_the_path_and_how_to_get_them(cls, hint, tmp_path):
    missing = tmp_path / "weights" / "model.safetensors"
    with pytest.raises(FileNotFoundError) as err:
        cls.from_pretrained(missing)
    assert str(missing) in str(err.value) and hint in str(err.value)
    assert "Nothing is downloaded" in str(err.value)
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "README.md").write_text("no weights")
    with pytest.raises(FileNotFoundError, match=r"no .* weights file .* under"):
        cls.from_pretrained(empty)
    two = tmp_path / "two"
    two.mkdir()
    (two / "a.safetensors").write_bytes(b"")
    (two / "b.pth").write_bytes(b"")
    with pytest.raises(ValueError, match=r"several .* weight files .*a\.safetensors, b\.pth"):
        cls.from_pretrained(two)


def test_missing_vision_extra_says_what_to_install(monkeypatch, tmp_path):
    weights = tmp_path / "model.safetensors"
    weights.write_bytes(b"")
    monkeypatch.setitem(sys.modules, "timm", None)
    monkeypatch.setitem(sys.modules, "open_clip", None)
    for make in (
        DINOv2PatchEncoder,
        EVACLIPPatchEncoder,
        lambda: DINOv2PatchEncoder.from_pretrained(weights),
    ):
        with pytest.raises(ImportError, match=r"pip install 'sbp-rl\[vision\]'"):
            make()


@pytest.mark.skipif(
    importlib.util.find_spec("torchvision") is not None,
    reason="declares torchvision::nms, which would clash with an installed torchvision's ops",
)
def test_import_retried_without_torchvision_ops(tmp_path, monkeypatch):
    # Packages whose first import fails the way a torchvision without C++ ops makes it fail:
    # directly, or re-raised as an ImportError by a lazy importer (as transformers does).
    fail_once = (
        "import pathlib\n"
        "marker = pathlib.Path(__file__).with_suffix('.imported')\n"
        "if not marker.exists():\n"
        "    marker.touch()\n"
        "    try:\n"
        "        raise RuntimeError('operator torchvision::nms does not exist')\n"
        "    except RuntimeError as e:\n"
        "        {}\n"
        "OK = True\n"
    )
    (tmp_path / "fake_direct.py").write_text(fail_once.format("raise"))
    (tmp_path / "fake_lazy.py").write_text(
        fail_once.format("raise ModuleNotFoundError('Could not import module X') from e")
    )
    (tmp_path / "fake_broken.py").write_text("raise RuntimeError('unrelated')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    for name in ("fake_direct", "fake_lazy"):
        monkeypatch.delitem(sys.modules, name, raising=False)
        with pytest.warns(RuntimeWarning, match=r"C\+\+ operators do not load"):
            assert import_module(name).OK
    with pytest.raises(RuntimeError, match="unrelated"):
        import_module("fake_broken")
    with pytest.raises(ImportError):
        import_module("no_such_package_here")


def test_weights_found_in_a_cache_folder(tmp_path):
    snap = tmp_path / "models--timm--x" / "snapshots" / "abc123"
    snap.mkdir(parents=True)
    (snap / "model.safetensors").write_bytes(b"")
    (snap / "config.json").write_text("{}")
    found = vit._resolve_weights(tmp_path, "DINOv2", "")
    assert found == str(snap / "model.safetensors")


# ------------------------------------------------------------------ DINOv2 (tiny, random)


def test_dinov2_shapes_and_interface(timm):
    enc = DINOv2PatchEncoder(model_kwargs=TINY_DINO)
    assert isinstance(enc, PatchEncoder) and not enc.needs_segmentation
    assert enc.embed_dim == 48 and enc.patch_size == 14
    assert enc.name == "dinov2/vit_small_patch14_dinov2+random-init"
    assert enc.patch_grid(128, 96) == (16, 16)
    rgb = torch.randint(0, 256, (2, 3, 64, 80, 3), dtype=torch.uint8)
    y = enc(rgb)
    assert y.shape == (2, 3, 16, 16, 48) and y.dtype == torch.float32
    assert_close(y[1, 2], enc(rgb[1, 2]))
    assert_close(enc(rgb.float() / 255), y, atol=1e-4, rtol=1e-4)  # uint8 and [0, 1] floats
    free = DINOv2PatchEncoder(image_size=None, model_kwargs=TINY_DINO)
    assert free.patch_grid(64, 80) == (5, 6) and free(rgb[0]).shape == (3, 5, 6, 48)
    rect = DINOv2PatchEncoder(image_size=(112, 224), model_kwargs=TINY_DINO)
    assert rect(rgb[0]).shape == (3, 8, 16, 48)
    with pytest.raises(ValueError, match="multiple of the patch size 14"):
        DINOv2PatchEncoder(image_size=100, model_kwargs=TINY_DINO)
    with pytest.raises(ValueError, match=r"rgb must have shape \[\.\.\., H, W, 3\]"):
        enc(rgb[..., :2])


def test_dinov2_token_ij_sees_patch_cell_ij(timm):
    # With no transformer block, a token depends only on its own 14 x 14 pixels: changing the
    # pixels of geometry cell (i, j) must change token (i, j) and no other.
    enc = DINOv2PatchEncoder(image_size=None, model_kwargs={**TINY_DINO, "depth": 0})
    rgb = torch.randint(0, 256, (28, 42, 3), dtype=torch.uint8)
    grid = enc.patch_grid(28, 42)
    assert grid == (2, 3)
    base = enc(rgb)
    cells, _ = G.gather_patches(torch.arange(28 * 42).reshape(28, 42), grid)
    changed = rgb.clone().reshape(-1, 3)
    changed[cells[1, 2]] = 255 - changed[cells[1, 2]]
    diff = (enc(changed.reshape(28, 42, 3)) - base).abs().amax(-1)
    assert diff[1, 2] > 0 and (diff.flatten()[:-1] == 0).all()
    # With resizing (64 x 96 -> 4 x 6 tokens) the change concentrates in the same cell.
    enc = DINOv2PatchEncoder(image_size=(56, 84), model_kwargs={**TINY_DINO, "depth": 0})
    rgb = torch.randint(0, 256, (64, 96, 3), dtype=torch.uint8)
    cells, _ = G.gather_patches(torch.arange(64 * 96).reshape(64, 96), enc.patch_grid(64, 96))
    changed = rgb.clone().reshape(-1, 3)
    changed[cells[2, 4]] = 255 - changed[cells[2, 4]]
    diff = (enc(changed.reshape(64, 96, 3)) - enc(rgb)).abs().amax(-1)
    assert diff.argmax().item() == 2 * 6 + 4


def test_dinov2_weights_round_trip(timm, tmp_path):
    from safetensors.torch import save_file

    src = DINOv2PatchEncoder(model_kwargs=TINY_DINO)
    folder = tmp_path / "snapshot"
    folder.mkdir()
    save_file(src.trunk.state_dict(), folder / "model.safetensors")
    loaded = DINOv2PatchEncoder.from_pretrained(folder, model_kwargs=TINY_DINO)
    assert loaded.pretrained and loaded.name == "dinov2/vit_small_patch14_dinov2"
    rgb = torch.randint(0, 256, (1, 32, 32, 3), dtype=torch.uint8)
    assert_close(loaded(rgb), src(rgb))
    other = DINOv2PatchEncoder(model_kwargs=TINY_DINO)
    assert not torch.equal(other(rgb), src(rgb))
    assert_close(other.load_weights(folder / "model.safetensors")(rgb), src(rgb))


def test_dinov2_frozen(timm):
    enc = DINOv2PatchEncoder(model_kwargs=TINY_DINO).train()
    assert not enc.trunk.training
    assert not any(p.requires_grad for p in enc.parameters())


# ------------------------------------------------------------------ EVA-CLIP (tiny, random)


def test_eva_clip_shapes_and_text(eva):
    enc = eva
    assert enc.embed_dim == 32 and enc.patch_grid(128, 128) == (16, 16)
    assert enc.name == "eva-clip/EVA02-L-14+random-init"
    rgb = torch.randint(0, 256, (1, 48, 64, 3), dtype=torch.uint8)
    y = enc(rgb)
    assert y.shape == (1, 16, 16, 32)
    t = enc.encode_text(["red cube", "table"])
    assert t.shape == (2, 32)
    assert_close(t.norm(dim=-1), torch.ones(2))
    raw = EVACLIPPatchEncoder(project=False, model_kwargs=TINY_EVA)
    assert raw.embed_dim == 192 and raw(rgb).shape == (1, 16, 16, 192)
    assert raw.name == "eva-clip/EVA02-L-14/trunk+random-init"
    with pytest.raises(ValueError, match="project=True"):
        raw.encode_text(["x"])


def test_eva_clip_projection_matches_the_image_embedding(eva):
    # The class token through the same head is open_clip's image embedding: the patch tokens
    # are mapped into that space by that head.
    enc = eva
    rgb = torch.randint(0, 256, (1, 224, 224, 3), dtype=torch.uint8)
    x = enc._preprocess(rgb, (16, 16))
    with torch.no_grad():
        feats = enc.trunk.forward_features(x)
        assert_close(enc._project(feats[:, 0]), enc.clip.encode_image(x))
        patches = enc._project(feats[:, 1:]).reshape(1, 16, 16, -1)
    assert_close(enc(rgb), patches)


def test_eva_clip_weights_round_trip(eva, tmp_path):
    src = eva
    path = tmp_path / "open_clip_pytorch_model.bin"
    torch.save(src.clip.state_dict(), path)
    loaded = EVACLIPPatchEncoder.from_pretrained(tmp_path, model_kwargs=TINY_EVA)
    assert loaded.pretrained and loaded.name == "eva-clip/EVA02-L-14"
    rgb = torch.randint(0, 256, (1, 32, 32, 3), dtype=torch.uint8)
    assert_close(loaded(rgb), src(rgb))
    assert_close(loaded.encode_text(["cube"]), src.encode_text(["cube"]))


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_cuda(timm):
    enc = DINOv2PatchEncoder(model_kwargs=TINY_DINO)
    rgb = torch.randint(0, 256, (2, 32, 32, 3), dtype=torch.uint8)
    cpu = enc(rgb)
    gpu = enc.to("cuda")(rgb.cuda())
    assert gpu.device.type == "cuda"
    assert_close(gpu.cpu(), cpu, atol=1e-3, rtol=1e-3)
