import pytest
import torch

from sbp_rl.mapping import MappingDataset, Scan, build_dataset
from tests.mocks import BOX, BOX_HEIGHT, CAM, FLOOR, ROBOT, MockRGBDEnv, SegmentationPatchEncoder

LO, HI = (-1.0, -1.0, -0.05), (1.5, 1.0, 0.5)


def mock_scan(num_views: int = 3, size: int = 32) -> Scan:
    """Frames of the mock env's down-looking camera at x = 0, 0.1, 0.2, ... (floor, box, robot)."""
    env = MockRGBDEnv(obs_mode="state", size=size, speed=0.1)
    frames = []
    for v in range(num_views):
        env.t.fill_(v)
        frames.append(env.render_cameras())
    return Scan(
        torch.stack(frames),
        CAM,
        {FLOOR: "floor", BOX: "box", ROBOT: "robot"},
        torch.tensor([ROBOT]),
    )


def test_build_dataset_keeps_in_bounds_non_robot_patches():
    scan = mock_scan()
    encoder = SegmentationPatchEncoder(patch=4)
    data = build_dataset(scan, encoder, scene_id=2, bounds_min=LO, bounds_max=HI, views_per_batch=2)
    assert isinstance(data, MappingDataset) and data.embed_dim == encoder.embed_dim
    # 8 x 8 patches per view; the 2 x 2 bottom-left ones are all robot pixels and are dropped.
    assert len(data) == 3 * 60
    assert torch.equal(data.view_ids, torch.arange(3).repeat_interleave(60))
    assert (data.scene_ids == 2).all()
    on_box = torch.isclose(data.points[:, 2], torch.tensor(BOX_HEIGHT))
    on_floor = torch.isclose(data.points[:, 2], torch.tensor(0.0), atol=1e-6)
    assert (on_box | on_floor).all() and on_box.any()
    # Each kept patch carries the encoder's embedding of that patch.
    seg = scan.image("segmentation")
    emb = encoder(scan.image("rgb"), seg)  # [V, 8, 8, k]
    keep = torch.ones(3, 8, 8, dtype=torch.bool)
    keep[:, 6:, :2] = False
    torch.testing.assert_close(data.targets, emb[keep])
    # Patches placed on the box top are mostly box pixels: nearer the box's embedding.
    box, floor = encoder.table[BOX], encoder.table[FLOOR]
    assert (data.targets[on_box] @ box >= data.targets[on_box] @ floor - 1e-6).all()
    assert (data.targets[on_floor] @ floor > data.targets[on_floor] @ box).all()


def test_build_dataset_bounds_and_exclusion_options():
    scan = mock_scan(2)
    encoder = SegmentationPatchEncoder(patch=4)
    everything = build_dataset(scan, encoder, bounds_min=LO, bounds_max=HI, exclude_ids=[])
    assert len(everything) == 2 * 64  # the robot patches is kept when nothing is excluded
    high = build_dataset(scan, encoder, bounds_min=(-1, -1, 0.1), bounds_max=HI)
    assert len(high) > 0 and (high.points[:, 2] > 0.1).all()  # only the box top is above 0.1 m
    far = build_dataset(scan, encoder, bounds_min=LO, bounds_max=HI, far=0.9)
    assert torch.isclose(far.points[:, 2], torch.tensor(BOX_HEIGHT)).all()  # floor is 1 m away
    with pytest.raises(ValueError, match="views_per_batch"):
        build_dataset(scan, encoder, bounds_min=LO, bounds_max=HI, views_per_batch=0)
    # 3-px patches straddle the robot's edge: dropped by default, kept (while enough of their
    # pixels have depth) with max_excluded_fraction=1.0
    coarse, odd = SegmentationPatchEncoder(patch=3), mock_scan(2, size=30)
    dropped = build_dataset(odd, coarse, bounds_min=LO, bounds_max=HI)
    kept = build_dataset(odd, coarse, bounds_min=LO, bounds_max=HI, max_excluded_fraction=1.0)
    assert len(dropped) < len(kept)


def test_patches_that_show_the_robot_keep_a_target_pooled_over_the_rest():
    # 3-px patches on 30-px frames straddle the robot block's edge.
    odd = mock_scan(2, size=30)
    pooling = SegmentationPatchEncoder(patch=3, pools_pixel_mask=True)
    mixing = SegmentationPatchEncoder(patch=3)
    kept = build_dataset(odd, pooling, bounds_min=LO, bounds_max=HI)  # default: 1.0 for pooling
    dropped = build_dataset(odd, pooling, bounds_min=LO, bounds_max=HI, max_excluded_fraction=0.0)
    assert len(kept) > len(dropped)
    assert len(build_dataset(odd, mixing, bounds_min=LO, bounds_max=HI)) == len(dropped)

    def robot_share(data):
        """Norm of each target outside the span of the floor's and the box's embeddings."""
        basis = torch.linalg.qr(pooling.table[[FLOOR, BOX]].T).Q  # [k, 2]
        return (data.targets - data.targets @ basis @ basis.T).norm(dim=-1)

    assert robot_share(kept).max() < 1e-5  # no target of a kept patch holds the robot
    blended = build_dataset(odd, mixing, bounds_min=LO, bounds_max=HI, max_excluded_fraction=1.0)
    assert robot_share(blended).max() > 0.1  # (what pooling over every pixel gives)


def test_dataset_views_and_scenes():
    scan = mock_scan(4)
    data = build_dataset(scan, SegmentationPatchEncoder(patch=4), bounds_min=LO, bounds_max=HI)
    train, held = data.split_views(torch.tensor([1, 3]))
    assert len(train) + len(held) == len(data)
    assert set(held.view_ids.tolist()) == {1, 3} and set(train.view_ids.tolist()) == {0, 2}
    both = torch.cat(
        [
            data,
            MappingDataset(
                **{**data.to_dict(), "scene_ids": data.scene_ids + 1}, batch_size=data.batch_size
            ),
        ]
    )
    assert len(both.scene(1)) == len(data) and torch.equal(both.scene(1).points, data.points)


def test_scan_checks_and_selects_views():
    scan = mock_scan(3)
    two = scan.select([0, 2])
    assert len(two) == 2 and torch.equal(two.image("depth"), scan.image("depth")[[0, 2]])
    with pytest.raises(KeyError, match="frames lack"):
        Scan(scan.frames.exclude(("sensor_data", CAM, "depth")), CAM)
    with pytest.raises(ValueError, match=r"batch size \[V\]"):
        Scan(scan.frames[0], CAM)
