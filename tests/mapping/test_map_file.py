import os

import pytest
import torch

from sbp_rl.mapping import map_file
from sbp_rl.mapping.map_file import MapFileError, MapMismatchError, load_map, save_map
from sbp_rl.modules.latent_map.decoder import LatentDecoder
from sbp_rl.modules.latent_map.hash_grid import HashGridMap

LO, HI = (-1.0, -1.0, 0.0), (1.0, 1.0, 1.0)


class Foreign:
    """Any class: weights_only loading must refuse it."""


def fitted_grid(hashed=False, num_maps=2):
    torch.manual_seed(0)
    grid = HashGridMap(LO, HI, (0.5, 0.25), 4, num_maps=num_maps, hashed=hashed, table_size=512)
    with torch.no_grad():
        grid.table.normal_()
    pts = torch.rand(num_maps, 50, 3) * (torch.tensor(HI) - torch.tensor(LO)) + torch.tensor(LO)
    grid.mark_observed(pts)
    return grid, pts


@pytest.mark.parametrize("hashed", [False, True])
def test_round_trip_is_exact(tmp_path, hashed):
    grid, pts = fitted_grid(hashed)
    decoder = LatentDecoder(grid.get_out_dim(), 16, hidden_dim=8)
    path = tmp_path / "maps" / "scene_3.pt"
    written = save_map(path, grid, 1, encoder_name="dinov2_vits14", embed_dim=384, decoder=decoder)
    assert os.listdir(path.parent) == ["scene_3.pt"]  # no temporary left behind
    loaded = load_map(path)
    assert loaded.config == grid.config
    assert (loaded.encoder_name, loaded.embed_dim) == ("dinov2_vits14", 384)
    assert loaded.decoder_fingerprint == decoder.fingerprint()
    for a, b in zip(
        (*loaded.rows, *loaded.values, *loaded.observed),
        (*written.rows, *written.values, *written.observed),
        strict=True,
    ):
        assert torch.equal(a, b)
    assert torch.equal(loaded.values[1], grid.level_table(1)[1, loaded.rows[1]].detach())

    # Loaded into another slot of a grid built from the file's config: same features, same marks.
    fresh = HashGridMap.from_config(loaded.config, num_maps=3)
    prior = load_map(path, fresh, map_id=2, expect={"decoder_fingerprint": decoder.fingerprint()})
    assert torch.equal(fresh.observed[2], grid.observed[1])
    feats, valid = fresh(pts[1], map_ids=2)
    ref, _ = grid(pts[1], map_ids=1)
    assert valid.all() and torch.equal(feats, ref)
    # The same in-memory prior applies again, to another slot.
    fresh.reset_maps([0], prior)
    for lvl in range(2):
        rows = prior.rows[lvl]
        assert torch.equal(fresh.level_table(lvl)[0, rows], fresh.level_table(lvl)[2, rows])
    assert torch.equal(fresh.observed[0], fresh.observed[2])


def test_mismatch_names_every_field(tmp_path):
    grid, _ = fitted_grid()
    path = tmp_path / "m.pt"
    save_map(path, grid, encoder_name="dinov2_vits14", embed_dim=384, decoder="ab12")
    other = HashGridMap(LO, (1.0, 1.0, 1.5), (0.5, 0.2), 4)
    with pytest.raises(MapMismatchError) as info:
        load_map(path, other, expect={"encoder_name": "eva_clip", "decoder_fingerprint": "ab12"})
    msg = str(info.value)
    assert "bounds_max: expected (1.0, 1.0, 1.5), found (1.0, 1.0, 1.0)" in msg
    assert "resolutions: expected (0.5, 0.2), found (0.5, 0.25)" in msg
    assert "encoder_name: expected 'eva_clip', found 'dinov2_vits14'" in msg
    assert set(info.value.differences) == {"bounds_max", "resolutions", "encoder_name"}
    with pytest.raises(MapMismatchError, match="hashed: expected True, found False"):
        load_map(path, expect={"hashed": True, "embed_dim": 384})
    with pytest.raises(ValueError, match="unknown expect fields"):
        load_map(path, expect={"bounds": LO})


def test_corrupt_and_foreign_files_fail_clearly(tmp_path):
    grid, _ = fitted_grid(hashed=True)
    good = tmp_path / "good.pt"
    save_map(good, grid, encoder_name="e", embed_dim=8)
    data = good.read_bytes()
    cases = {
        "truncated": data[: len(data) // 2],
        "garbage": b"not a map file at all",
        "empty": b"",
    }
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(MapFileError, match="cannot read map file"):
            load_map(tmp_path / name)
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    with pytest.raises(MapFileError, match="not an sbp-rl map"):
        load_map(tmp_path / "other.pt")
    torch.save({"x": Foreign()}, tmp_path / "pickle.pt")  # arbitrary objects are refused
    with pytest.raises(MapFileError, match="cannot read map file"):
        load_map(tmp_path / "pickle.pt")
    payload = torch.load(good, weights_only=True)
    payload["version"] = map_file.FORMAT_VERSION + 1
    torch.save(payload, tmp_path / "newer.pt")
    with pytest.raises(MapFileError, match="newer than this sbp-rl reads"):
        load_map(tmp_path / "newer.pt")
    payload = torch.load(good, weights_only=True)
    payload["levels"][0]["rows"] = payload["levels"][0]["rows"] + 10**6
    torch.save(payload, tmp_path / "range.pt")
    with pytest.raises(MapFileError, match=r"level 0 rows must be sorted unique ids in \[0, 512\)"):
        load_map(tmp_path / "range.pt")
    for name, edit, match in (
        (
            "nan.pt",
            lambda p: p["levels"][1]["values"].view(-1)[:1].fill_(float("nan")),
            "NaN or inf",
        ),
        (
            "inf.pt",
            lambda p: p["levels"][0]["values"].view(-1)[:1].fill_(float("inf")),
            "NaN or inf",
        ),
        ("bool_dim.pt", lambda p: p.update(embed_dim=True), "embed_dim an int >= 1, got True"),
    ):
        payload = torch.load(good, weights_only=True)
        edit(payload)
        torch.save(payload, tmp_path / name)
        with pytest.raises(MapFileError, match=match) as err:
            load_map(tmp_path / name)
        assert name in str(err.value)  # the error names the file
    with pytest.raises(FileNotFoundError):
        load_map(tmp_path / "missing.pt")


def test_failed_write_keeps_the_old_file(tmp_path, monkeypatch):
    grid, _ = fitted_grid()
    path = tmp_path / "m.pt"
    save_map(path, grid, encoder_name="e", embed_dim=8)
    before = path.read_bytes()

    def broken_save(obj, f):
        f.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(map_file.torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        save_map(path, grid, 1, encoder_name="e", embed_dim=8)
    assert path.read_bytes() == before and os.listdir(tmp_path) == ["m.pt"]


def test_arguments_and_dtype(tmp_path):
    grid, _ = fitted_grid()
    path = tmp_path / "m.pt"
    with pytest.raises(ValueError, match="encoder_name"):
        save_map(path, grid, encoder_name="", embed_dim=8)
    with pytest.raises(ValueError, match="embed_dim"):
        save_map(path, grid, encoder_name="e", embed_dim=0)
    save_map(path, grid.export_sparse(0), encoder_name="e", embed_dim=8)
    prior = load_map(path, dtype=torch.float64)
    assert prior.values[0].dtype == torch.float64 and prior.rows[0].dtype == torch.int64
    with pytest.raises(ValueError, match="map_id needs a grid"):
        load_map(path, map_id=0)
