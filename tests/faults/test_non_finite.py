"""NaN and infinity are refused where they are made (a diverged map or decoder fit, a NaN
metric) and where they are read, naming the file: never a file that fails something else later."""

from __future__ import annotations

import json

import pytest
import torch

from sbp_rl.mapping.decoder_file import DecoderFileError, load_decoder, save_decoder
from sbp_rl.mapping.map_file import save_map
from sbp_rl.modules.latent_map.decoder import LatentDecoder
from sbp_rl.modules.latent_map.hash_grid import HashGridMap
from sbp_rl.train.eval_files import EvalFileError, read_eval_json, write_eval_json

METRICS = {f"eval/id/{m}": 0.5 for m in ("success_once", "success_at_end", "reward", "episodes")}


def test_a_diverged_map_is_not_written(tmp_path):
    grid = HashGridMap((0, 0, 0), (1, 1, 1), resolutions=(0.5, 0.25), features_per_level=4)
    grid.mark_observed(torch.rand(100, 3))
    with torch.no_grad():
        grid.table[0].fill_(float("nan"))
    path = tmp_path / "scene_000.pt"
    with pytest.raises(ValueError, match=r"scene_000\.pt.*NaN or inf.*nothing was written"):
        save_map(path, grid, encoder_name="oracle", embed_dim=384)
    assert not path.exists()


def test_a_diverged_decoder_is_neither_written_nor_read(tmp_path):
    decoder = LatentDecoder(8, 16, hidden_dim=4)
    path = tmp_path / "decoder.pt"
    save_decoder(path, decoder, encoder_name="oracle")
    with torch.no_grad():
        decoder.net[0].weight[0, 0] = float("inf")
    with pytest.raises(ValueError, match=r"weights \['net\.0\.weight'\] hold NaN or inf"):
        save_decoder(tmp_path / "other.pt", decoder, encoder_name="oracle")
    assert not (tmp_path / "other.pt").exists()
    payload = torch.load(path, weights_only=True)  # a file made NaN after the fact, with a
    payload["state_dict"]["net.0.weight"][0, 0] = float("nan")  # fingerprint that matches it
    nan = LatentDecoder(8, 16, hidden_dim=4)
    nan.load_state_dict(payload["state_dict"])
    payload["fingerprint"] = nan.fingerprint()
    torch.save(payload, path)
    with pytest.raises(DecoderFileError, match=r"decoder\.pt.*net\.0\.weight.*NaN or inf"):
        load_decoder(path)


def test_nan_metrics_are_neither_written_nor_read(tmp_path):
    out = tmp_path / "eval.json"
    with pytest.raises(ValueError, match=r"eval/id/reward.*NaN or infinite"):
        write_eval_json(
            out, "No map", "TabletopReach-v1", {**METRICS, "eval/id/reward": float("nan")}, None
        )
    episodes = {"id": {"success_at_end": [1.0, float("inf")]}}
    with pytest.raises(ValueError, match=r"episodes/id/success_at_end"):
        write_eval_json(out, "No map", "TabletopReach-v1", METRICS, None, episodes=episodes)
    assert not out.exists()
    write_eval_json(out, "No map", "TabletopReach-v1", METRICS, None)
    assert read_eval_json(out).metrics["eval/id/reward"] == 0.5
    for constant in ("NaN", "Infinity", "-Infinity"):  # what Python's json writes for them
        out.write_text(
            out.read_text().replace('"eval/id/reward": 0.5', f'"eval/id/reward": {constant}')
        )
        with pytest.raises(EvalFileError, match=rf"eval\.json.*{constant} is not a JSON number"):
            read_eval_json(out)
        data = json.loads(out.read_text())
        data["eval/id/reward"] = 0.5
        out.write_text(json.dumps(data))
