import os

import numpy as np
import pytest
import torch
from PIL import Image

from sbp_rl.mapping import pca_colors, render_points_png, similarity_colors, write_ply


def clusters(n_per: int = 50):
    """Three well separated clusters in a 16-d feature space, at three places."""
    g = torch.Generator().manual_seed(0)
    means = 5 * torch.randn(3, 16, generator=g)
    labels = torch.arange(3).repeat_interleave(n_per)
    features = means[labels] + 0.1 * torch.randn(3 * n_per, 16, generator=g)
    coords = torch.rand(3 * n_per, 3, generator=g) + labels[:, None].float()
    return coords, features, labels


def test_pca_colors_separate_clusters_deterministically():
    _, features, labels = clusters()
    rgb = pca_colors(features)
    assert rgb.shape == (150, 3) and rgb.dtype == torch.float32
    assert rgb.min() >= 0 and rgb.max() <= 1
    torch.testing.assert_close(pca_colors(features.clone()), rgb)
    means = torch.stack([rgb[labels == c].mean(0) for c in range(3)])
    spread = max(float(rgb[labels == c].std(0).max()) for c in range(3))
    gaps = torch.cdist(means, means)[~torch.eye(3, dtype=torch.bool)]
    assert float(gaps.min()) > 5 * spread  # clusters far apart in colour, tight inside
    two = pca_colors(features[:, :2])
    assert torch.equal(two[:, 2], torch.full((150,), 0.5))
    with pytest.raises(ValueError, match=r"\[M, k\]"):
        pca_colors(torch.zeros(0, 4))


def test_similarity_colors_follow_the_colormap():
    values = torch.tensor([-1.0, 0.0, 1.0])
    rgb = similarity_colors(values, cmap="gray")
    torch.testing.assert_close(rgb[:, 0], torch.tensor([0.0, 0.5, 1.0]), atol=0.01, rtol=0)
    fixed = similarity_colors(values, cmap="gray", vmin=0.0, vmax=1.0)
    torch.testing.assert_close(fixed[:, 0], torch.tensor([0.0, 0.0, 1.0]), atol=0.01, rtol=0)


@pytest.mark.parametrize("binary", [True, False])
def test_write_ply_round_trip(tmp_path, binary):
    coords, features, _ = clusters(4)
    colors = pca_colors(features)
    path = tmp_path / "out" / "map.ply"
    path.parent.mkdir()
    path.write_text("old")
    assert write_ply(path, coords, colors, binary=binary) == path
    assert os.listdir(path.parent) == ["map.ply"]  # replaced, no temporary left
    data = path.read_bytes()
    header, body = data.split(b"end_header\n", 1)
    lines = header.decode().splitlines()
    assert lines[0] == "ply" and f"element vertex {len(coords)}" in lines
    assert ("binary_little_endian" in lines[1]) == binary
    if binary:
        rows = np.frombuffer(body, dtype=[("p", "<f4", 3), ("c", "u1", 3)])
        xyz, rgb = rows["p"], rows["c"]
    else:
        table = np.array([line.split() for line in body.decode().splitlines()], dtype=float)
        xyz, rgb = table[:, :3], table[:, 3:]
    np.testing.assert_allclose(xyz, coords.numpy(), rtol=1e-5)
    np.testing.assert_array_equal(rgb, np.round(colors.numpy().astype(np.float64) * 255))


def test_render_points_png_writes_one_panel_per_viewpoint(tmp_path):
    coords, features, _ = clusters(20)
    path = tmp_path / "view.png"
    out = render_points_png(
        path,
        coords,
        pca_colors(features),
        viewpoints=[(30, 0), (30, 90)],
        panel_inches=2.0,
        dpi=50,
        title="clusters",
        markers={"found": coords[0], "true": coords[1]},
    )
    assert out == path and os.listdir(tmp_path) == ["view.png"]
    with Image.open(path) as image:
        assert image.format == "PNG" and image.size[0] == 2 * 2 * 50
        pixels = np.asarray(image.convert("RGB"))
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 20  # not a blank canvas
    with pytest.raises(ValueError, match="colors"):
        render_points_png(path, coords, torch.zeros(3, 3))
    with pytest.raises(ValueError, match="viewpoints"):
        render_points_png(path, coords, pca_colors(features), viewpoints=[])
