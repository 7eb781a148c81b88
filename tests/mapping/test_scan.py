import math

import pytest
import torch

from sbp_rl.geometry import project
from sbp_rl.mapping import build_dataset, fit_maps, localize, sample_views, scan_scene
from sbp_rl.mapping.query import vertex_similarity
from sbp_rl.modules.encoders.patch import OracleSemanticEncoder
from sbp_rl.modules.latent_map.decoder import LatentDecoder
from sbp_rl.modules.latent_map.hash_grid import HashGridMap

SIZE = 128
LO, HI, RES = (-0.3, -0.3, -0.02), (0.3, 0.3, 0.2), (0.08, 0.04)
VIEW_KWARGS = {"radius": (0.5, 0.7), "elevation_deg": (35.0, 65.0), "azimuth_deg": (-140.0, 140.0)}


@pytest.fixture
def one_thread():
    """Small fitting steps: one thread avoids OpenMP stalls on a shared 2-core machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_sample_views_cover_the_ring_as_asked():
    g = torch.Generator().manual_seed(0)
    centre = torch.tensor([0.1, -0.2, 0.05])
    views = sample_views(
        12, centre.tolist(), radius=(0.5, 0.7), elevation_deg=(20, 60), azimuth_deg=(-90, 90),
        target_jitter=0.03, generator=g,
    )  # fmt: skip
    assert views.eye.shape == views.target.shape == (12, 3)
    assert ((views.target - centre).abs() <= 0.03 + 1e-6).all()
    offset = views.eye - views.target
    dist = offset.norm(dim=-1)
    assert ((dist >= 0.5 - 1e-5) & (dist <= 0.7 + 1e-5)).all()
    elevation = torch.rad2deg(torch.asin(offset[:, 2] / dist))
    assert ((elevation >= 20 - 1e-3) & (elevation <= 60 + 1e-3)).all()
    azimuth = torch.rad2deg(torch.atan2(offset[:, 1], offset[:, 0]))
    sector = torch.floor((azimuth + 90) / 15)  # one view per 15-degree sector, in order
    assert torch.equal(sector, torch.arange(12, dtype=sector.dtype))
    again = sample_views(
        12, centre.tolist(), radius=(0.5, 0.7), elevation_deg=(20, 60), azimuth_deg=(-90, 90),
        target_jitter=0.03, generator=torch.Generator().manual_seed(0),
    )  # fmt: skip
    assert torch.equal(again.eye, views.eye)
    for kwargs, match in (
        ({"num_views": 0}, "num_views"),
        ({"elevation_deg": (10, 90)}, "elevation_deg"),
        ({"radius": (0.8, 0.5)}, "radius"),
        ({"target_jitter": -1.0}, "target_jitter"),
    ):
        with pytest.raises(ValueError, match=match):
            sample_views(**{"num_views": 3, "centre": (0, 0, 0), **kwargs})


def check_views(scan, views, image_size):
    c2w = scan.image("cam2world_gl")
    torch.testing.assert_close(c2w[:, :3, 3], views.eye, atol=1e-4, rtol=0)
    centre = project(
        views.target[:, None], scan.image("intrinsic_cv"), extrinsic_cv=scan.image("extrinsic_cv")
    )
    torch.testing.assert_close(
        centre.uv[:, 0], torch.full((len(views.eye), 2), image_size / 2), atol=0.05, rtol=0
    )


@pytest.fixture(scope="module")
def pickcube():
    """A PickCube-v1 scene scanned from 8 poses (the fixed base camera moved around).

    The env stays open until the module's tests are done: while any env is open, the renderer
    keeps its compiled shaders, and the next env's first frame costs a fraction of a second
    instead of many seconds.
    """
    from sbp_rl.envs import ManiSkillEnv

    env = ManiSkillEnv(
        "PickCube-v1",
        obs_mode="state",
        sim_backend="cpu",
        sensor_configs={"width": SIZE, "height": SIZE, "fov": 1.0},
    )
    try:
        env.set_seed(1)
        env.reset()
        camera = env.unwrapped._sensors["base_camera"].camera
        before = camera.get_local_pose().raw_pose.clone()
        views = sample_views(
            8, (0.0, 0.0, 0.05), **VIEW_KWARGS, generator=torch.Generator().manual_seed(0)
        )
        scan = scan_scene(env, views)
        encoder = OracleSemanticEncoder.from_segmentation_id_map(
            env.unwrapped.segmentation_id_map, {"table-workspace": "table"}, patch_size=4
        )
        yield {
            "scan": scan,
            "views": views,
            "encoder": encoder,
            "cube": env.unwrapped.cube.pose.p[0].clone(),
            "robot_ids": env.robot_segmentation_ids.clone(),
            "pose_before": before,
            "pose_after": camera.get_local_pose().raw_pose.clone(),
        }
    finally:
        env.close()


@pytest.mark.maniskill
def test_scan_moves_the_camera_to_every_view_and_back(pickcube):
    scan, views = pickcube["scan"], pickcube["views"]
    assert len(scan) == 8 and scan.camera == "base_camera"
    assert scan.image("rgb").shape == (8, SIZE, SIZE, 3) and scan.image("rgb").dtype == torch.uint8
    assert scan.image("depth").dtype == torch.int16 and scan.image("segmentation").shape == (
        8,
        SIZE,
        SIZE,
        1,
    )
    check_views(scan, views, SIZE)
    torch.testing.assert_close(pickcube["pose_after"], pickcube["pose_before"])
    assert torch.equal(scan.exclude_ids, pickcube["robot_ids"].cpu())
    assert "cube" in scan.segmentation_names.values() and "goal_site" not in scan.object_positions
    torch.testing.assert_close(scan.object_positions["cube"], pickcube["cube"].cpu())
    assert scan.render_seconds.shape == (8,) and (scan.render_seconds > 0).all()
    cube_id = next(i for i, n in scan.segmentation_names.items() if n == "cube")
    assert (scan.image("segmentation") == cube_id).flatten(1).any(
        1
    ).sum() >= 6  # cube in most views


@pytest.mark.maniskill
def test_oracle_scan_localises_the_cube_within_one_finest_cell(pickcube, one_thread):
    scan, encoder = pickcube["scan"], pickcube["encoder"]
    data = build_dataset(scan, encoder, bounds_min=LO, bounds_max=HI)
    assert (
        len(data) > 2000
        and ((data.points >= torch.tensor(LO)) & (data.points <= torch.tensor(HI))).all()
    )
    torch.manual_seed(0)
    grid = HashGridMap(LO, HI, RES, features_per_level=4)
    decoder = LatentDecoder(grid.get_out_dim(), encoder.embed_dim, hidden_dim=64)
    fit_maps(grid, decoder, data, steps=150, batch_size=2048, lr=2e-2, decoder_lr=3e-3,
             generator=torch.Generator().manual_seed(0))  # fmt: skip
    query = encoder.text_encoder.encode(["cube"])[0]
    xyz, score = localize(grid, decoder, query)
    error = float((xyz - pickcube["cube"].cpu()).norm())
    assert error < RES[-1], f"cube located {error:.3f} m from its centre (finest cell {RES[-1]} m)"
    assert float(score) > 0.9
    # The map tells the cube from the table around it: the vertices most like "table" lie away
    # from the cube (their centroid may not: the table surrounds it), and at the cube's own
    # vertices "cube" wins.
    coords, sim = vertex_similarity(grid, decoder, encoder.text_encoder.encode(["cube", "table"]))
    dist = (coords - pickcube["cube"].cpu()).norm(dim=-1)
    assert (dist[sim[1].topk(8).indices] > 2 * RES[-1]).all()
    at_cube = dist < RES[-1]
    assert at_cube.any() and (sim[0, at_cube] > sim[1, at_cube]).all()


@pytest.mark.maniskill
def test_scan_with_a_camera_mounted_on_the_robot(pickcube):  # pickcube: keeps the shaders warm
    from sbp_rl.envs import ManiSkillEnv

    env = ManiSkillEnv(
        "SequentialPickPlace-v1", obs_mode="state", sim_backend="cpu",
        sensor_configs={"width": 64, "height": 64}, split="train", scene_id=0,
    )  # fmt: skip
    try:
        env.reset()
        camera = env.unwrapped._sensors["hand_camera"]
        assert camera.entity is not None  # mounted on the wrist
        before = camera.camera.get_local_pose().raw_pose.clone()
        views = sample_views(
            2, (0.0, 0.0, 0.05), **VIEW_KWARGS, generator=torch.Generator().manual_seed(1)
        )
        scan = scan_scene(env, views, camera="hand_camera")
        check_views(scan, views, 64)
        torch.testing.assert_close(camera.camera.get_local_pose().raw_pose, before)
        assert math.isclose(float(scan.object_positions["red cube"][2]), 0.02, abs_tol=1e-3)
        with pytest.raises(KeyError, match="not one of the env's sensor cameras"):
            scan_scene(env, views, camera="nope")
    finally:
        env.close()
