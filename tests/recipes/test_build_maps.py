"""The build_maps recipe through Hydra: a tiny real run, and config errors caught before any work."""

import contextlib
import io
import json
import math
import os
import sys
from pathlib import Path

import pytest
import torch
from hydra.errors import ConfigCompositionException
from torchrl.envs import TransformedEnv

from sbp_rl.curves import read_scalar
from sbp_rl.envs.tasks.scene_splits import tabletop_scene_set
from sbp_rl.mapping import load_decoder, load_map, save_decoder
from sbp_rl.modules.latent_map.decoder import LatentDecoder
from sbp_rl.modules.latent_map.hash_grid import HashGridMap
from sbp_rl.transforms import LatentMapTransform
from tests.mocks import CAM, MockRGBDEnv
from tests.recipes import recipe_helpers
from tests.recipes.recipe_helpers import compose_config, load_module, recipe_dir

RECIPE = recipe_dir("build_maps")
TINY = [
    "threads=1",
    "env.task=TabletopReach-v1",  # its scene kwargs reach SequentialPickPlace-v1 through **kwargs
    "scenes.pretrain_ids=[0,1]",
    "scenes.new_ids=[2]",
    "scan.num_views=3",
    "scan.held_out_views=1",
    "env.image_size=64",
    "fit.pretrain_steps=20",
    "fit.new_steps=15",
    "fit.batch_size=512",
    "decoder.hidden_dim=32",
    "query.objects=[red cube]",
    "pictures.scene_ids=[2]",
    "pictures.viewpoints=[[40,-60]]",
    "pictures.dpi=30",
]


def run_recipe(run_dir: Path, *overrides: str, monkeypatch: pytest.MonkeyPatch) -> str:
    """Run the script's Hydra entry point in this process (as ``python build_maps.py ...`` would).

    In-process, the run skips a fresh interpreter's imports. The script's ``from utils import ...``
    gets the recipe's utils; the working folder, torch's thread count and ``sys.argv`` are restored
    afterwards. Returns what the script printed.
    """
    monkeypatch.setitem(sys.modules, "utils", load_utils())
    script = load_module("build_maps_script", RECIPE / "build_maps.py")
    argv = ["build_maps.py", f"--config-path={RECIPE}", f"hydra.run.dir={run_dir}", *overrides]
    monkeypatch.setattr(sys, "argv", argv)
    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
    cwd, threads, out = os.getcwd(), torch.get_num_threads(), io.StringIO()
    try:
        with contextlib.redirect_stdout(out):
            script.main()
    finally:
        torch.set_num_threads(threads)
        assert os.getcwd() == cwd
    return out.getvalue()


def load_utils():
    return recipe_helpers.load_utils("build_maps")


def config(*overrides: str):
    return compose_config("build_maps", overrides)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("build_maps")
    with pytest.MonkeyPatch.context() as monkeypatch:
        printed = run_recipe(run_dir, *TINY, monkeypatch=monkeypatch)
    return run_dir, printed


@pytest.mark.maniskill
def test_tiny_run_writes_maps_decoder_summary_and_pictures(tiny_run):
    run_dir, printed = tiny_run
    assert "held-out cos" in printed and "render_ms_per_view_median" in printed
    summary = json.loads((run_dir / "summary.json").read_text())
    decoder = load_decoder(run_dir / summary["decoder_file"])
    assert decoder.fingerprint() == summary["decoder_fingerprint"]
    assert [s["scene_id"] for s in summary["scenes"]] == [0, 1, 2]
    assert [s["group"] for s in summary["scenes"]] == ["pretrain", "pretrain", "new"]
    for scene in summary["scenes"]:
        assert -1 <= scene["held_out_cosine"] <= 1 and scene["held_out_points"] > 0
        assert math.isfinite(scene["localisation_error_m"]["red cube"])
        # each map is of the scene it is named after (not of a scene drawn by the reset seed)
        cube = tabletop_scene_set("train").targets[scene["scene_id"], 0, :2]
        assert scene["true_position"]["red cube"][:2] == pytest.approx(cube.tolist(), abs=1e-5)
        prior = load_map(
            run_dir / scene["map_file"],
            expect={
                "encoder_name": summary["encoder"],
                "embed_dim": 384,
                "decoder_fingerprint": decoder.fingerprint(),
                **summary["grid"],
            },
        )
        assert prior.num_rows > 0
    for name in ("pca_train_002.png", "pca_train_002.ply", "query_red_cube_train_002.png"):
        assert (run_dir / "figures" / name).stat().st_size > 100
    timings = summary["timings"]
    assert {"scan_s", "fit_pretrain_s", "fit_new_s", "render_ms_per_view_median", "total_s"} <= set(
        timings
    )
    # the TorchRL logger has the fit losses, each scene's scores and the pictures
    (logged,) = (run_dir / "maps_logging").iterdir()
    cosines = read_scalar(run_dir, "maps/held_out_cosine")
    assert cosines == [
        (s["scene_id"], pytest.approx(s["held_out_cosine"])) for s in summary["scenes"]
    ]
    assert read_scalar(run_dir, "fit/pretrain/loss")[0][0] == 0
    assert "maps/pca_train_002" in (logged / "images.txt").read_text()


@pytest.mark.maniskill
def test_the_maps_are_priors_of_the_latent_map_transform(tiny_run):
    run_dir, _ = tiny_run
    summary = json.loads((run_dir / "summary.json").read_text())
    paths = {int(k): run_dir / v for k, v in summary["maps"].items()}
    decoder = load_decoder(run_dir / summary["decoder_file"])
    config_ = load_map(paths[0]).config
    transform = LatentMapTransform(
        config_, decoder, None, cameras=[CAM], mode="offline", priors=paths, exclude_ids=None
    )
    env = TransformedEnv(MockRGBDEnv(obs_mode="state", num_scenes=3), transform)
    for scene in (0, 1, 2):
        td = env.reset()
        assert int(td["extra", "scene_id"]) == scene
        expected = HashGridMap.from_config(config_, init_scale=0.0)
        load_map(paths[scene], expected, map_id=0)
        latents, _ = expected(expected.vertex_coords(-1))
        torch.testing.assert_close(td["map", "latent"], latents.detach())
        mask = expected.observed_mask(-1)[0] & expected.vertex_in_bounds(-1)
        assert torch.equal(td["map", "mask"], mask) and mask.any()


def test_unknown_keys_fail_at_composition():
    with pytest.raises(ConfigCompositionException, match="bogus"):
        config("scan.bogus=1")


def test_config_errors_name_the_problem(tmp_path):
    utils = load_utils()
    check = utils.check_config
    for overrides, match in (
        (["scenes.new_ids=[150]"], r"scenes \[150\] do not exist in split 'train'"),
        (
            ["env.task=PickCub-v1"],
            r"env.task 'PickCub-v1' is not a registered .* did you mean \['PickCube-v1'",
        ),
        (["scenes.new_ids=[1]"], r"scenes \[1\] are in both"),
        (["env.split=bogus"], "env.split must be one of"),
        (["scan.held_out_views=20"], "scan.held_out_views"),
        (["encoder.name=dinov2"], r"encoder: the patch encoder must be one of \['oracle'"),
        (["encoder.name=efficientnet_lite0", "encoder.strides=[12]"], "encoder.strides"),
        (["query.min_fraction=0"], r"query.min_fraction must be in \(0, 1\]"),
        (["grid.resolutions=[0.02,0.08]"], "grid: resolutions must be strictly decreasing"),
        (["pictures.scene_ids=[9]"], r"pictures.scene_ids \[9\] are not scenes of this run"),
        (["scenes.pretrain_ids=[]"], "nothing trains the decoder"),
        (["logger.log_interval=0"], "logger.log_interval"),
        (
            ["dataset.max_excluded_fraction=1.5"],
            r"dataset.max_excluded_fraction must be a number in",
        ),
        (["logger.backend=mlflow"], "logger.backend must be"),
        (["fit.batch_size=0"], r"fit.batch_size must be an integer >= 1, got 0"),
        (["fit.grid_lr=-1"], r"fit.grid_lr must be a finite number > 0"),
        (["fit.decoder_lr=0"], r"fit.decoder_lr must be a finite number > 0"),
        (["fit.pretrain_steps=-5"], r"fit.pretrain_steps must be an integer >= 0"),
        (["decoder.hidden_dim=0"], r"decoder.hidden_dim must be an integer >= 1"),
        (["scan.radius=[-0.1,0.5]"], r"scan.radius must lie above 0 m"),
        (["scan.radius=[0.9,0.5]"], r"scan.radius must be \[lo, hi\]"),
        (["scan.elevation_deg=[10,100]"], r"scan.elevation_deg must lie in \[-90, 90\]"),
    ):
        with pytest.raises(utils.ConfigError, match=match):
            check(config(*overrides))
    plan = check(config())
    assert [s.scene_id for s in plan.scenes] == [0, 1, 2, 3] and plan.scene_kwargs
    # a task that forwards **kwargs to SequentialPickPlace-v1 takes its split and scene ids too
    assert check(config("env.task=TabletopReach-v1", "env.split=ood")).scene_kwargs

    # A decoder file: compatible, incompatible (other grid, other encoder), missing.
    cfg = config()
    grid_config = utils.make_grid_config(cfg)
    d = len(grid_config.resolutions) * grid_config.features_per_level
    good, bad = tmp_path / "good.pt", tmp_path / "bad.pt"
    save_decoder(
        good, LatentDecoder(d, 384), encoder_name=plan.encoder_name, grid_config=grid_config
    )
    save_decoder(bad, LatentDecoder(d, 16), encoder_name="dinov2/vit_small_patch14_dinov2")
    reuse = ["scenes.pretrain_ids=[]", "scenes.new_ids=[4]"]
    assert check(config(*reuse, f"decoder.load={good}")).scenes[0].group == "new"
    with pytest.raises(utils.ConfigError, match="features_per_level: expected 16, found 8"):
        check(config(*reuse, f"decoder.load={good}", "grid.features_per_level=16"))
    with pytest.raises(utils.ConfigError, match="out_dim: expected 384, found 16.*encoder_name"):
        check(config(*reuse, f"decoder.load={bad}"))
    with pytest.raises(utils.ConfigError, match="no decoder file"):
        check(config(*reuse, f"decoder.load={tmp_path / 'missing.pt'}"))
    with pytest.raises(utils.ConfigError, match="set scenes.pretrain_ids=\\[\\]"):
        check(config(f"decoder.load={good}"))


def test_a_config_error_stops_the_script_before_any_work(tmp_path, monkeypatch, capsys):
    with pytest.raises(SystemExit) as info:
        run_recipe(tmp_path, "scenes.new_ids=[150]", monkeypatch=monkeypatch)
    assert info.value.code != 0
    err = capsys.readouterr().err
    assert "scenes [150] do not exist in split 'train'" in err
    assert not (tmp_path / "maps").exists() and not (tmp_path / "summary.json").exists()
    assert "scan:" not in err  # no scanning started


def test_a_run_dir_in_use_is_refused_before_any_work(tmp_path, monkeypatch, capsys):
    from sbp_rl.run_lock import RunLock

    with RunLock(tmp_path), pytest.raises(SystemExit) as info:
        run_recipe(tmp_path, *TINY, monkeypatch=monkeypatch)
    err = capsys.readouterr().err
    assert info.value.code != 0 and f"run dir {str(tmp_path)!r} is in use" in err
    assert not (tmp_path / "maps").exists() and "scan:" not in err


@pytest.mark.maniskill
def test_the_readmes_latent_map_example_runs_on_maps_where_the_main_job_writes_them(
    tiny_run, tmp_path
):
    """The README's "A latent map on any RGB-D env" block, as written, on this run's maps laid
    out as the main job lays out its own (outputs/quickstart/maps, .../build_maps_train)."""
    import subprocess

    run_dir, _ = tiny_run
    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    section = readme.split("## A latent map on any RGB-D env\n")[1]
    block = section.split("```python\n")[1].split("```")[0]
    quickstart = tmp_path / "outputs" / "quickstart"
    quickstart.mkdir(parents=True)
    (quickstart / "maps").symlink_to(run_dir / "maps")
    (quickstart / "build_maps_train").symlink_to(run_dir)
    check = '\nassert td["next", "map", "latent"].shape[:2] == (20, td["next", "map", "mask"].shape[-1])'
    proc = subprocess.run(
        [sys.executable, "-c", block + check],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]


@pytest.mark.maniskill
def test_real_encoder_maps_query_by_the_training_scans_exemplars(tmp_path, monkeypatch):
    """``encoder.name=efficientnet_lite0``: the maps distil the pretrained backbone's features of
    RGB alone; the objects are queried by their exemplars from the pre-training run's scans
    (written beside the decoder), which a run on other scenes with that decoder reads."""
    real = ["encoder.name=efficientnet_lite0", "encoder.strides=[8]", "env.image_size=128"]
    train = [*TINY, *real, "scenes.pretrain_ids=[0]", "scenes.new_ids=[]", "pictures.scene_ids=[]"]
    run_recipe(tmp_path / "train", *train, monkeypatch=monkeypatch)
    summary = json.loads((tmp_path / "train" / "summary.json").read_text())
    assert summary["encoder"] == "efficientnet-lite0/s8" and summary["embed_dim"] == 40
    assert "training scenes' scans" in summary["queries"]
    exemplars = torch.load(tmp_path / "train" / "exemplars.pt", weights_only=True)
    assert exemplars["names"] == ["red cube"] and exemplars["queries"].shape == (1, 40)
    (scene,) = summary["scenes"]
    assert 0.0 < scene["held_out_cosine"] <= 1.0
    assert math.isfinite(scene["localisation_error_m"]["red cube"])
    losses = [v for _, v in read_scalar(tmp_path / "train", "fit/pretrain/loss")]
    assert losses[-1] < losses[0]  # the map and decoder learn the backbone's features
    decoder = tmp_path / "train" / "decoder.pt"
    other = [
        *TINY,
        *real,
        "scenes.pretrain_ids=[]",
        "scenes.new_ids=[3]",
        f"decoder.load={decoder}",
    ]
    run_recipe(tmp_path / "new", *other, "pictures.scene_ids=[]", monkeypatch=monkeypatch)
    (scene,) = json.loads((tmp_path / "new" / "summary.json").read_text())["scenes"]
    assert math.isfinite(scene["localisation_error_m"]["red cube"])
    assert not (tmp_path / "new" / "exemplars.pt").exists()  # it read the training run's
