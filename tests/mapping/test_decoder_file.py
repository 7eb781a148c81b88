import os

import pytest
import torch

from sbp_rl.mapping import DecoderFileError, DecoderMismatchError, load_decoder, save_decoder
from sbp_rl.modules.latent_map.decoder import LatentDecoder
from sbp_rl.modules.latent_map.grid_config import GridConfig

CONFIG = GridConfig((-1.0, -1.0, 0.0), (1.0, 1.0, 1.0), (0.2, 0.1), 4, False, None)


def saved(tmp_path):
    torch.manual_seed(0)
    decoder = LatentDecoder(8, 16, hidden_dim=12, num_layers=2)
    path = tmp_path / "d" / "decoder.pt"
    fingerprint = save_decoder(path, decoder, encoder_name="oracle-semantic/x", grid_config=CONFIG)
    return decoder, path, fingerprint


def test_round_trip_is_bit_identical(tmp_path):
    decoder, path, fingerprint = saved(tmp_path)
    assert os.listdir(path.parent) == ["decoder.pt"] and fingerprint == decoder.fingerprint()
    loaded = load_decoder(
        path,
        expect={
            "in_dim": 8,
            "out_dim": 16,
            "hidden_dim": 12,
            "num_layers": 2,
            "encoder_name": "oracle-semantic/x",
            "fingerprint": fingerprint,
            "resolutions": [0.2, 0.1],
            "features_per_level": 4,
        },
    )
    assert loaded.fingerprint() == fingerprint
    for (k, a), b in zip(decoder.state_dict().items(), loaded.state_dict().values(), strict=True):
        assert torch.equal(a, b), k
    x = torch.randn(3, 8)
    torch.testing.assert_close(loaded(x), decoder(x))


def test_mismatch_names_every_field(tmp_path):
    _, path, _ = saved(tmp_path)
    with pytest.raises(DecoderMismatchError) as info:
        load_decoder(
            path,
            expect={"out_dim": 384, "features_per_level": 8, "encoder_name": "oracle-semantic/x"},
        )
    assert set(info.value.differences) == {"out_dim", "features_per_level"}
    assert "out_dim: expected 384, found 16" in str(info.value)
    with pytest.raises(ValueError, match="unknown expect fields"):
        load_decoder(path, expect={"bogus": 1})


def test_bad_files_fail_clearly(tmp_path):
    decoder, path, _ = saved(tmp_path)
    with pytest.raises(FileNotFoundError, match="no decoder file"):
        load_decoder(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a zip")
    with pytest.raises(DecoderFileError, match="cannot read"):
        load_decoder(tmp_path / "junk.pt")
    payload = torch.load(path, weights_only=True)
    torch.save({**payload, "format": "other"}, tmp_path / "other.pt")
    with pytest.raises(DecoderFileError, match="not an sbp-rl decoder file"):
        load_decoder(tmp_path / "other.pt")
    torch.save({**payload, "version": 99}, tmp_path / "new.pt")
    with pytest.raises(DecoderFileError, match="version 99"):
        load_decoder(tmp_path / "new.pt")
    tampered = {k: v.clone() for k, v in payload["state_dict"].items()}
    next(iter(tampered.values())).add_(1.0)
    torch.save({**payload, "state_dict": tampered}, tmp_path / "tampered.pt")
    with pytest.raises(DecoderFileError, match="fingerprint"):
        load_decoder(tmp_path / "tampered.pt")
    # an architecture that the weights do not fit (hidden_dim=200000 would first allocate
    # hundreds of GB): refused before anything is built
    huge = {**payload["architecture"], "hidden_dim": 200000}
    torch.save({**payload, "architecture": huge}, tmp_path / "huge.pt")
    with pytest.raises(DecoderFileError, match="do not fit its recorded architecture"):
        load_decoder(tmp_path / "huge.pt")
    with pytest.raises(TypeError, match="LatentDecoder"):
        save_decoder(tmp_path / "x.pt", torch.nn.Linear(2, 2), encoder_name="e")
