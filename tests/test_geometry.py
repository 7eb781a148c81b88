"""Camera geometry: back-projection, projection, masks and patch grids, on synthetic cameras and
on a real ManiSkill render."""

import math

import pytest
import torch
from torch.testing import assert_close

from sbp_rl import geometry as G

H, W = 12, 16


def intrinsics(fx=10.0, fy=11.0, cx=W / 2, cy=H / 2, dtype=torch.float32):
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=dtype)


def look_at(eye, target, up=(0.0, 0.0, 1.0)):
    """Camera -> world pose in OpenCV axes (x right, y down, z forward)."""
    eye, target, up = (torch.tensor(v, dtype=torch.float64) for v in (eye, target, up))
    z = target - eye
    z = z / z.norm()
    x = torch.linalg.cross(z, up)
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    pose = torch.eye(4, dtype=torch.float64)
    pose[:3, :3] = torch.stack((x, y, z), dim=1)
    pose[:3, 3] = eye
    return pose.float()


def both_poses(c2w_cv):
    """ManiSkill's two pose encodings of one camera -> world OpenCV pose."""
    extrinsic = torch.linalg.inv(c2w_cv)[..., :3, :]
    gl = c2w_cv @ torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0]))
    return extrinsic, gl


def ground_depth(k, c2w_cv, height=H, width=W):
    """Depth (camera z, metres) of the plane world z = 0 seen by a camera, as [H, W, 1]."""
    uv = G.pixel_centres(height, width, dtype=torch.float64)
    pix = torch.cat((uv, torch.ones_like(uv[..., :1])), dim=-1)
    rays = pix @ torch.linalg.inv(k.double()).T @ c2w_cv[:3, :3].double().T  # camera z = 1
    t = -c2w_cv[2, 3].double() / rays[..., 2]
    return t[..., None].float()


# ------------------------------------------------------------------ poses


def test_pose_conversions_agree_and_invert():
    c2w = look_at((0.3, -0.2, 0.6), (0.0, 0.1, 0.0))
    extrinsic, gl = both_poses(c2w)
    assert_close(G.cam2world_cv(extrinsic_cv=extrinsic), c2w, atol=1e-6, rtol=0)
    assert_close(G.cam2world_cv(cam2world_gl=gl), c2w, atol=1e-6, rtol=0)
    for kw in ({"extrinsic_cv": extrinsic}, {"cam2world_gl": gl}):
        assert_close(G.world2cam_cv(**kw) @ G.cam2world_cv(**kw), torch.eye(4), atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="exactly one"):
        G.cam2world_cv()
    with pytest.raises(ValueError, match="exactly one"):
        G.cam2world_cv(extrinsic_cv=extrinsic, cam2world_gl=gl)
    with pytest.raises(ValueError, match=r"extrinsic_cv must have shape"):
        G.cam2world_cv(extrinsic_cv=torch.eye(3))


# ------------------------------------------------------------------ back-projection


def test_fronto_parallel_plane():
    k = intrinsics()
    depth = torch.full((H, W, 1), 1.5)
    pts = G.backproject_depth(depth, k, extrinsic_cv=torch.eye(4)[:3])
    assert pts.shape == (H, W, 3)
    assert_close(pts[..., 2], torch.full((H, W), 1.5))
    v, u = 3, 5
    assert_close(pts[v, u, 0], torch.tensor((u + 0.5 - W / 2) / 10.0 * 1.5))
    assert_close(pts[v, u, 1], torch.tensor((v + 0.5 - H / 2) / 11.0 * 1.5))


@pytest.mark.parametrize("pose_kind", ["extrinsic_cv", "cam2world_gl"])
def test_tilted_camera_sees_ground_plane(pose_kind):
    k = intrinsics()
    c2w = look_at((0.3, 0.1, 0.8), (-0.2, 0.0, 0.0))
    extrinsic, gl = both_poses(c2w)
    pose = {"extrinsic_cv": extrinsic, "cam2world_gl": gl}[pose_kind]
    depth = ground_depth(k, c2w)
    pts = G.backproject_depth(depth, k, **{pose_kind: pose})
    assert_close(pts[..., 2], torch.zeros(H, W), atol=1e-5, rtol=0)
    # ManiSkill's int16 millimetres: the plane within the quantisation error.
    depth_mm = (depth * 1000).round().to(torch.int16)
    pts_mm = G.backproject_depth(depth_mm, k, **{pose_kind: pose})
    assert pts_mm[..., 2].abs().max() < 2e-3


def test_round_trip_project_backproject():
    k = intrinsics()
    c2w = look_at((0.3, 0.1, 0.8), (-0.2, 0.0, 0.0))
    extrinsic, gl = both_poses(c2w)
    depth = ground_depth(k, c2w)
    for kw in ({"extrinsic_cv": extrinsic}, {"cam2world_gl": gl}):
        pts = G.backproject_depth(depth, k, **kw)
        proj = G.project(pts.reshape(-1, 3), k, image_size=(H, W), **kw)
        assert_close(proj.uv, G.pixel_centres(H, W).reshape(-1, 2), atol=1e-4, rtol=0)
        assert_close(proj.depth, depth.reshape(-1), atol=1e-5, rtol=1e-5)
        assert proj.in_view.all()
        assert_close(proj.uv.floor().long(), G.pixel_centres(H, W).reshape(-1, 2).long())


def test_batched_cameras_broadcast():
    k = torch.stack([intrinsics(), intrinsics(fx=20.0, fy=20.0)])  # [2, 3, 3]
    c2w = torch.stack([look_at((0.3, 0.1, 0.8), (0, 0, 0)), look_at((-0.4, 0.2, 1.0), (0, 0, 0))])
    extrinsic, gl = both_poses(c2w)
    depth = torch.stack([ground_depth(k[i], c2w[i]) for i in range(2)])  # [2, H, W, 1]
    pts = G.backproject_depth(depth, k, cam2world_gl=gl)
    assert pts.shape == (2, H, W, 3)
    for i in range(2):
        single = G.backproject_depth(depth[i], k[i], extrinsic_cv=extrinsic[i])
        assert_close(pts[i], single, atol=1e-5, rtol=0)
    # One camera for a [3, 2] batch of depth images.
    many = G.backproject_depth(depth[0].expand(3, 2, H, W, 1), k[0], extrinsic_cv=extrinsic[0])
    assert many.shape == (3, 2, H, W, 3)
    assert_close(many[2, 1], pts[0], atol=1e-5, rtol=0)
    proj = G.project(pts.reshape(2, -1, 3), k, extrinsic_cv=extrinsic)
    assert_close(
        proj.uv, G.pixel_centres(H, W).reshape(1, -1, 2).expand(2, -1, -1), atol=1e-4, rtol=0
    )


def test_project_in_view():
    k = intrinsics()
    pts = torch.tensor(
        [
            [0.0, 0.0, 1.0],  # image centre
            [0.0, 0.0, -1.0],  # behind
            [10.0, 0.0, 1.0],  # right of the image
            [0.0, -10.0, 1.0],  # above the image
            [0.0, 0.0, 0.05],  # in front but closer than near
        ]
    )
    out = G.project(pts, k, extrinsic_cv=torch.eye(4)[:3], image_size=(H, W), near=0.1)
    assert out.in_view.tolist() == [True, False, False, False, False]
    assert_close(out.uv[0], torch.tensor([W / 2, H / 2]))
    # Without image_size only the depth test applies.
    out = G.project(pts, k, extrinsic_cv=torch.eye(4)[:3])
    assert out.in_view.tolist() == [True, False, True, True, True]
    with pytest.raises(ValueError, match=r"points must have shape"):
        G.project(pts[0], k, extrinsic_cv=torch.eye(4)[:3])


# ------------------------------------------------------------------ masks


def test_invalid_depth_masks():
    k = intrinsics()
    depth = torch.full((H, W, 1), 1.0)
    depth[0, 0], depth[0, 1], depth[0, 2], depth[0, 3] = 0.0, math.nan, math.inf, 5.0
    depth[0, 4] = -1.0
    out = G.backproject(depth, k, extrinsic_cv=torch.eye(4)[:3], far=4.0)
    expected = torch.ones(H, W, dtype=torch.bool)
    expected[0, :5] = False
    assert torch.equal(out.valid, expected)
    assert torch.isfinite(out.points).all()
    assert (out.points[0, :5] == 0).all()
    # Without far, 5 m is valid.
    assert G.backproject(depth, k, extrinsic_cv=torch.eye(4)[:3]).valid[0, 3]
    # int16 millimetres: 0 is no hit; a wrapped (negative) value is invalid too.
    mm = torch.full((H, W, 1), 1000, dtype=torch.int16)
    mm[1, 1], mm[1, 2] = 0, -3000
    valid = G.backproject(mm, k, extrinsic_cv=torch.eye(4)[:3]).valid
    assert not valid[1, 1] and not valid[1, 2] and valid.sum() == H * W - 2


def test_out_of_bounds_mask():
    k = intrinsics()
    depth = torch.full((H, W, 1), 1.0)
    depth[:, : W // 2] = 3.0
    out = G.backproject(
        depth, k, extrinsic_cv=torch.eye(4)[:3], bounds_min=[-1, -1, 0], bounds_max=[1, 1, 2]
    )
    assert out.valid[:, W // 2 :].all() and not out.valid[:, : W // 2].any()
    assert G.in_bounds_mask(
        torch.tensor([[1.0, 1.0, 2.0], [1.0, 1.0, 2.001]]), [0] * 3, [1, 1, 2]
    ).tolist() == [
        True,
        False,
    ]
    assert not G.in_bounds_mask(torch.tensor([math.nan, 0.0, 0.0]), [-1] * 3, [1] * 3)
    with pytest.raises(ValueError, match="both bounds_min and bounds_max"):
        G.backproject(depth, k, extrinsic_cv=torch.eye(4)[:3], bounds_min=[0, 0, 0])
    with pytest.raises(ValueError, match=r"bounds_min must have shape \[3\]"):
        G.in_bounds_mask(torch.zeros(2, 3), [0, 0], [1, 1, 1])


def test_excluded_ids():
    k = intrinsics()
    depth = torch.full((2, H, W, 1), 800, dtype=torch.int16)
    seg = torch.full((2, H, W, 1), 16, dtype=torch.int16)
    seg[0, :3] = 5
    seg[1, :, :2] = 12
    robot = torch.tensor([1, 5, 12, 13])
    out = G.backproject(
        depth, k, extrinsic_cv=torch.eye(4)[:3], segmentation=seg, exclude_ids=robot
    )
    assert torch.equal(out.valid, seg[..., 0] == 16)
    # A list of ids works too, as does int64 segmentation.
    out2 = G.backproject(
        depth, k, extrinsic_cv=torch.eye(4)[:3], segmentation=seg.long(), exclude_ids=[1, 5, 12, 13]
    )
    assert torch.equal(out.valid, out2.valid)
    with pytest.raises(ValueError, match="exclude_ids needs segmentation"):
        G.backproject(depth, k, extrinsic_cv=torch.eye(4)[:3], exclude_ids=robot)
    with pytest.raises(ValueError, match=r"segmentation must have shape \[\.\.\., H, W, 1\]"):
        G.backproject(
            depth, k, extrinsic_cv=torch.eye(4)[:3], segmentation=seg[..., 0], exclude_ids=robot
        )
    with pytest.raises(ValueError, match="ids must be 1-D"):
        G.segmentation_mask(seg, torch.tensor([[1]]))


@pytest.mark.parametrize(
    "ids",
    [[3, 7, 7, 40], [0], [], [-2, 5], [32767], [5, 2**40]],
    ids=["ids", "zero", "none", "neg", "big", "huge"],
)
def test_segmentation_mask_equals_isin(ids):
    seg = torch.randint(-5, 60, (2, 9, 11, 1), generator=torch.Generator().manual_seed(0))
    seg[0, 0, 0] = 32767
    for dtype in (torch.int16, torch.int32, torch.int64):
        expected = torch.isin(seg[..., 0], torch.tensor(ids, dtype=torch.long))
        assert torch.equal(G.segmentation_mask(seg.to(dtype), ids), expected), dtype


def test_depth_must_be_channels_last():
    with pytest.raises(ValueError, match=r"depth must have shape \[\.\.\., H, W, 1\]"):
        G.backproject_depth(torch.ones(H, W), intrinsics(), extrinsic_cv=torch.eye(4)[:3])
    with pytest.raises(ValueError, match=r"intrinsic_cv must have shape \[\.\.\., 3, 3\]"):
        G.backproject_depth(torch.ones(H, W, 1), torch.eye(4), extrinsic_cv=torch.eye(4)[:3])


# ------------------------------------------------------------------ patches


@pytest.mark.parametrize("size,grid", [((12, 16), (3, 4)), ((13, 17), (4, 5)), ((7, 9), (7, 9))])
def test_gather_patches_partitions_pixels(size, grid):
    ids = torch.arange(size[0] * size[1]).reshape(size)
    cells, real = G.gather_patches(ids, grid)
    assert cells.shape[:2] == grid and real.shape == cells.shape
    seen = cells[real]
    assert torch.equal(seen.sort().values, ids.flatten())  # every pixel exactly once
    # The patch centres are the centres of those cells.
    uv = G.pixel_centres(*size)
    u_cells, _ = G.gather_patches(uv[..., 0], grid)
    v_cells, _ = G.gather_patches(uv[..., 1], grid)
    centres = G.patch_centres(*size, grid)
    lo_u = torch.where(real, u_cells, math.inf).amin(-1) - 0.5
    hi_u = torch.where(real, u_cells, -math.inf).amax(-1) + 0.5
    lo_v = torch.where(real, v_cells, math.inf).amin(-1) - 0.5
    hi_v = torch.where(real, v_cells, -math.inf).amax(-1) + 0.5
    assert_close(centres[..., 0], (lo_u + hi_u) / 2)
    assert_close(centres[..., 1], (lo_v + hi_v) / 2)


def test_gather_patches_orders_each_cells_pixels_row_major_over_batch_dims():
    x = torch.randn(2, 3, 12, 16)
    for grid in ((3, 4), (12, 16), (1, 1)):
        cells, real = G.gather_patches(x, grid)
        lh, lw = 12 // grid[0], 16 // grid[1]
        assert cells.shape == (2, 3, *grid, lh * lw) and real.all()
        for i, j in ((0, 0), (grid[0] - 1, grid[1] - 1), (grid[0] // 2, 0)):
            block = x[..., i * lh : (i + 1) * lh, j * lw : (j + 1) * lw]
            assert torch.equal(cells[..., i, j, :], block.flatten(-2))


def test_patch_grid_errors():
    with pytest.raises(ValueError, match=r"grid\[0\] must be in \[1, 4\]"):
        G.gather_patches(torch.zeros(4, 4), (5, 2))
    with pytest.raises(ValueError, match="grid must be two positive ints"):
        G.patch_centres(4, 4, (0, 2))


def test_patch_points_on_plane_and_at_patch_centres():
    k = intrinsics()
    c2w = look_at((0.3, 0.1, 0.8), (-0.2, 0.0, 0.0))
    extrinsic, gl = both_poses(c2w)
    depth = ground_depth(k, c2w)
    grid = (3, 4)
    out = G.backproject_patches(depth, k, grid, cam2world_gl=gl)
    assert out.points.shape == (3, 4, 3) and out.valid.all()
    # Median depth on the centre ray of a tilted plane: off the plane by at most the depth
    # spread inside one patch, and exactly on the centre ray.
    proj = G.project(out.points.reshape(-1, 3), k, extrinsic_cv=extrinsic)
    assert_close(proj.uv, G.patch_centres(H, W, grid).reshape(-1, 2), atol=1e-4, rtol=0)
    assert out.points[..., 2].abs().max() < 0.1
    # Fronto-parallel plane: patch points are exactly on it.
    flat = G.backproject_patches(torch.full((H, W, 1), 2.0), k, grid, extrinsic_cv=torch.eye(4)[:3])
    assert_close(flat.points[..., 2], torch.full(grid, 2.0))


def test_patch_validity_fraction():
    k = intrinsics()
    eye = torch.eye(4)[:3]
    # One 4 x 4 patch grid over a 4 x 4 image: 16 pixels in one patch.
    depth = torch.full((4, 4, 1), 2000, dtype=torch.int16)
    seg = torch.full((4, 4, 1), 16, dtype=torch.int16)
    kk = intrinsics(fx=4.0, fy=4.0, cx=2.0, cy=2.0)
    depth[0, :3] = 0  # 3 pixels of no depth -> 13 / 16 valid
    for frac, ok in ((0.8, True), (13 / 16, True), (0.85, False)):
        out = G.backproject_patches(depth, kk, (1, 1), extrinsic_cv=eye, min_valid_fraction=frac)
        assert out.valid.item() is ok, frac
    # A patch half on the robot: the robot is closer (0.5 m) than the table behind (2 m).
    depth = torch.full((4, 4, 1), 2000, dtype=torch.int16)
    depth[:, :2] = 500
    seg[:, :2] = 3
    common = {"extrinsic_cv": eye, "segmentation": seg, "exclude_ids": torch.tensor([3])}
    assert not G.backproject_patches(depth, kk, (1, 1), **common).valid.item()  # shows the robot
    common["max_excluded_fraction"] = 0.5  # (a target that mixes the robot in, if allowed)
    half = G.backproject_patches(depth, kk, (1, 1), min_valid_fraction=0.5, **common)
    assert half.valid.item()
    assert_close(half.points[0, 0, 2], torch.tensor(2.0))  # the table's depth, never the robot's
    assert not G.backproject_patches(
        depth, kk, (1, 1), min_valid_fraction=0.6, **common
    ).valid.item()
    # Without the exclusion the median is one of the two depths present, not an average.
    z = G.backproject_patches(depth, kk, (1, 1), extrinsic_cv=eye).points[0, 0, 2].item()
    assert z in (0.5, 2.0)
    # No valid pixel: invalid even with min_valid_fraction = 0, and the point is zero.
    none = G.backproject_patches(
        torch.zeros(4, 4, 1), kk, (2, 2), extrinsic_cv=eye, min_valid_fraction=0.0
    )
    assert not none.valid.any() and (none.points == 0).all()
    with pytest.raises(ValueError, match="min_valid_fraction"):
        G.backproject_patches(depth, k, (1, 1), extrinsic_cv=eye, min_valid_fraction=1.5)


def test_patch_bounds_and_batch():
    kk = intrinsics(fx=4.0, fy=4.0, cx=4.0, cy=4.0)
    depth = torch.full((2, 8, 8, 1), 1.0)
    depth[1, :, 4:] = 3.0  # right half of the second image beyond the box
    out = G.backproject_patches(
        depth,
        kk,
        (2, 2),
        extrinsic_cv=torch.eye(4)[:3],
        bounds_min=[-2, -2, 0],
        bounds_max=[2, 2, 2],
    )
    assert out.points.shape == (2, 2, 2, 3)
    assert out.valid[0].all()
    assert out.valid[1, :, 0].all() and not out.valid[1, :, 1].any()


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_cuda_matches_cpu():
    k = intrinsics()
    c2w = look_at((0.3, 0.1, 0.8), (-0.2, 0.0, 0.0))
    extrinsic, gl = both_poses(c2w)
    depth = (ground_depth(k, c2w) * 1000).to(torch.int16)
    seg = torch.full((H, W, 1), 16, dtype=torch.int16)
    seg[:4, :4] = 3
    kw = {"segmentation": seg, "exclude_ids": torch.tensor([3]), "far": 5.0}
    cpu = G.backproject_patches(depth, k, (3, 4), cam2world_gl=gl, **kw)
    kw = {"segmentation": seg.cuda(), "exclude_ids": torch.tensor([3]).cuda(), "far": 5.0}
    gpu = G.backproject_patches(depth.cuda(), k.cuda(), (3, 4), cam2world_gl=gl.cuda(), **kw)
    assert gpu.points.device.type == "cuda"
    assert_close(gpu.points.cpu(), cpu.points, atol=1e-5, rtol=0)
    assert torch.equal(gpu.valid.cpu(), cpu.valid)


# ------------------------------------------------------------------ a real ManiSkill render


@pytest.fixture(scope="module")
def pick_cube_frame():
    gym = pytest.importorskip("gymnasium")
    pytest.importorskip("mani_skill.envs")
    env = gym.make(
        "PickCube-v1",
        obs_mode="rgb+depth+segmentation",
        sim_backend="cpu",
        num_envs=1,
        sensor_configs={"width": 128, "height": 128},
    )
    try:
        obs, _ = env.reset(seed=0)
        u = env.unwrapped
        frame = {
            "depth": obs["sensor_data"]["base_camera"]["depth"],
            "segmentation": obs["sensor_data"]["base_camera"]["segmentation"],
            **obs["sensor_param"]["base_camera"],
            "cube_pose": u.cube.pose.to_transformation_matrix()[0],
            "cube_half_size": float(u.cube_half_size),
            "cube_id": u.cube._objs[0].per_scene_id,
            "robot_ids": torch.tensor(
                [link._objs[0].entity.per_scene_id for link in u.agent.robot.links]
            ),
        }
    finally:
        env.close()
    return frame


def _ray_box_hits(origin, rays, box_pose, half):
    """Entry points of rays (world, [N, 3]) into an oriented cube; also a hit flag."""
    rot, centre = box_pose[:3, :3], box_pose[:3, 3]
    o, d = (origin - centre) @ rot, rays @ rot
    t1, t2 = (-half - o) / d, (half - o) / d
    t_near = torch.minimum(t1, t2).amax(-1)
    t_far = torch.maximum(t1, t2).amin(-1)
    return origin + t_near[:, None] * rays, t_near <= t_far


@pytest.mark.maniskill
def test_maniskill_cube_pixels_land_on_the_cube(pick_cube_frame):
    f = pick_cube_frame
    k, ext, gl = f["intrinsic_cv"], f["extrinsic_cv"], f["cam2world_gl"]
    a = G.backproject(f["depth"], k, extrinsic_cv=ext, segmentation=f["segmentation"])
    b = G.backproject(f["depth"], k, cam2world_gl=gl, segmentation=f["segmentation"])
    assert_close(a.points, b.points, atol=1e-5, rtol=0)  # both pose paths agree
    cube = f["segmentation"][0, ..., 0] == f["cube_id"]
    assert cube.sum() >= 15, "the cube should cover some pixels of the default camera"
    pts = a.points[0][cube]
    assert a.valid[0][cube].all()

    pose, half = f["cube_pose"], f["cube_half_size"]
    local = (pts - pose[:3, 3]) @ pose[:3, :3]
    # Every point on the cube's surface, within 2 mm (depth is quantised to 1 mm).
    assert local.abs().amax() <= half + 2e-3
    assert (local.abs().amax(-1) - half).abs().max() <= 2e-3
    assert (pts - pose[:3, 3]).norm(dim=-1).max() <= half * math.sqrt(3) + 2e-3

    # Each pixel against the exact ray-cube intersection of its centre ray.
    c2w = G.cam2world_cv(extrinsic_cv=ext)[0]
    uv = G.pixel_centres(*cube.shape)[cube]
    rays = (
        torch.cat((uv, torch.ones_like(uv[:, :1])), -1) @ torch.linalg.inv(k[0]).T @ c2w[:3, :3].T
    )
    hits, hit = _ray_box_hits(c2w[:3, 3], rays, pose, half)
    assert hit.float().mean() >= 0.95
    err = (hits[hit] - pts[hit]).norm(dim=-1)
    assert err.max() <= 3e-3 and err.median() <= 1.5e-3

    # The mean lies near the centroid of the visible faces' centres.
    cam_local = (c2w[:3, 3] - pose[:3, 3]) @ pose[:3, :3]
    faces = [
        torch.eye(3)[axis] * sign * half
        for axis in range(3)
        for sign in (-1.0, 1.0)
        if sign * cam_local[axis] > half
    ]
    centroid = torch.stack(faces).mean(0) @ pose[:3, :3].T + pose[:3, 3]
    assert (pts.mean(0) - centroid).norm() <= 0.01

    # Round trip into the same camera.
    proj = G.project(a.points.reshape(1, -1, 3), k, cam2world_gl=gl, image_size=cube.shape)
    assert_close(proj.uv, G.pixel_centres(*cube.shape).reshape(1, -1, 2), atol=1e-3, rtol=0)


@pytest.mark.maniskill
def test_maniskill_robot_pixels_excluded(pick_cube_frame):
    f = pick_cube_frame
    k, ext = f["intrinsic_cv"], f["extrinsic_cv"]
    seg, robot = f["segmentation"], f["robot_ids"]
    on_robot = torch.isin(seg[..., 0].long(), robot)
    assert on_robot.any(), "the robot should be in view"
    out = G.backproject(f["depth"], k, extrinsic_cv=ext, segmentation=seg, exclude_ids=robot)
    assert not out.valid[on_robot].any()
    assert out.valid[~on_robot].all()  # the ground fills the rest of the view
    patches = G.backproject_patches(
        f["depth"], k, (16, 16), extrinsic_cv=ext, segmentation=seg, exclude_ids=robot
    )
    cells, _ = G.gather_patches(on_robot.float(), (16, 16))
    robot_frac = cells.mean(-1)
    assert not patches.valid[robot_frac > 0.5].any()
    assert patches.valid[robot_frac == 0].all()


def test_patches_showing_excluded_pixels_are_dropped():
    """A patch's embedding pools all its pixels: one that shows the robot is no target."""
    from sbp_rl.geometry import backproject_patches

    K = torch.tensor([[2.0, 0.0, 2.0], [0.0, 2.0, 2.0], [0.0, 0.0, 1.0]])
    depth = torch.full((4, 4, 1), 2000, dtype=torch.int16)
    seg = torch.full((4, 4, 1), 16, dtype=torch.int16)
    seg[0, 0] = 3  # one robot pixel in the top-left patch
    kwargs = {"extrinsic_cv": torch.eye(4)[:3], "segmentation": seg, "exclude_ids": [3]}
    out = backproject_patches(depth, K, (2, 2), **kwargs)
    assert out.valid.tolist() == [[False, True], [True, True]]
    out = backproject_patches(depth, K, (2, 2), max_excluded_fraction=0.25, **kwargs)
    assert out.valid.all()
    with pytest.raises(ValueError, match="max_excluded_fraction"):
        backproject_patches(depth, K, (2, 2), max_excluded_fraction=1.5, **kwargs)
