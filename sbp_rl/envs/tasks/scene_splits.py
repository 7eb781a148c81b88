"""Scene configuration sets of the sbp-rl tasks: which arrangement a ``scene_id`` stands for.

Every configuration is generated from a fixed seed, so a ``(split, scene_id)`` pair names the same
scene on every machine; the offline map prior of that scene is keyed by the same pair.

Tabletop (``SequentialPickPlace-v1``): arrangements of a basket, two targets (the cube and the
cylinder) and three clutter boxes, in four splits:

- ``train`` (100): the basket beside the workspace (``|y|`` in ``[0.15, 0.25]``), the targets
  anywhere in the workspace except near the held-out goal places (``HELD_OUT_GOALS``);
- ``val`` and ``test`` (20 each): the basket in the workspace's middle (``|y| <= 0.07``) and each
  target within ``GOAL_JITTER`` of one of its held-out places, so that every validation and test
  goal lies at least ``NOVEL_GOAL_DISTANCE`` (the reach task's success radius) from every training
  goal of the same object, by construction (:func:`nearest_training_goal` measures it);
- ``ood`` (20): novel arrangements (the basket in the middle) whose goals are drawn like the
  training ones: a scene never seen, at goals close to seen ones.

Room (``OutOfViewPick-v1``): layouts of one furniture kit (dining table, side table, kitchen counter,
bookshelf) in a 6 m x 6 m room. Layout 0 is the training layout, layout 1 the novel (OOD) one and
layouts 2 and up are extra layouts for decoder pre-training. Each layout fixes the furniture poses,
the target's place and a set of robot start poses far from the target and facing away from it.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from functools import cache

import numpy as np

__all__ = [
    "CLUTTER_HALF_SIZES",
    "FURNITURE",
    "ROOM_HALF_EXTENT",
    "ROOM_SPLITS",
    "TABLETOP_NUM_SCENES",
    "TABLETOP_TASKS",
    "GOAL_JITTER",
    "HELD_OUT_GOALS",
    "NOVEL_GOAL_DISTANCE",
    "FurnitureSpec",
    "RoomLayout",
    "TabletopSceneSet",
    "check_scene_id",
    "room_layout",
    "room_split_ids",
    "nearest_training_goal",
    "tabletop_scene_set",
]

# --------------------------------------------------------------------------------------------- #
# Tabletop
# --------------------------------------------------------------------------------------------- #
TABLETOP_NUM_SCENES = {"train": 100, "ood": 20, "val": 20, "test": 20}
"""Number of arrangements per split of ``SequentialPickPlace-v1``."""

TABLETOP_TASKS = ("SequentialPickPlace-v1", "TabletopReach-v1")
"""The tasks played in the tabletop arrangements (they share scene ids, and so offline maps)."""

CLUTTER_HALF_SIZES = ((0.03, 0.05, 0.05), (0.045, 0.03, 0.04), (0.025, 0.025, 0.07))
"""Half sizes (x, y, z) of the three clutter boxes (m)."""

BASKET_INNER_HALF = 0.08
"""Half width of the (square) basket interior (m)."""

TARGET_RADIUS = 0.03
"""Footprint radius that bounds each target object (m)."""

NOVEL_GOAL_DISTANCE = 0.05
"""Least distance (m) of a validation or test goal from every training goal of the same object."""

GOAL_JITTER = 0.03
"""Radius (m) of the disc around its held-out place in which a validation or test target lies."""

_PLACES = {"A": (-0.13, 0.24), "B": (0.03, 0.24), "C": (-0.13, -0.24), "D": (0.03, -0.24)}
HELD_OUT_GOALS: dict[str, tuple[tuple[tuple[float, float], ...], ...]] = {
    "val": ((_PLACES["A"], _PLACES["D"]), (_PLACES["B"], _PLACES["C"])),
    "test": ((_PLACES["B"], _PLACES["C"]), (_PLACES["A"], _PLACES["D"])),
}
"""Split -> per target (the cube, the cylinder) the ``(x, y)`` places its goals are drawn around.
Each place is one object's validation place and the other's test place, so training targets keep
clear of all four: at least ``GOAL_JITTER + NOVEL_GOAL_DISTANCE`` (plus 5 mm) from each."""

_TRAIN_GOAL_CLEARANCE = GOAL_JITTER + NOVEL_GOAL_DISTANCE + 0.005
_TABLETOP_SEEDS = {"train": 1_000, "ood": 2_000, "val": 3_000, "test": 4_000}
# Basket centre regions: x range, |y| range. Disjoint in |y|: no held-out scene equals a training one.
_MIDDLE = ((-0.05, 0.05), (0.0, 0.07))
_BASKET_REGION = {
    "train": ((-0.15, 0.05), (0.15, 0.25)),
    "ood": _MIDDLE,
    "val": _MIDDLE,
    "test": _MIDDLE,
}
_TARGET_REGION = ((-0.2, 0.1), (-0.28, 0.28))
_CLUTTER_REGION = ((-0.3, 0.18), (-0.34, 0.34))
_BASKET_RADIUS = BASKET_INNER_HALF * math.sqrt(2) + 0.02
_FINGER_CLEARANCE = 0.07  # room for the open fingers and the wrist camera housing


@dataclass(frozen=True)
class TabletopSceneSet:
    """The arrangements of one tabletop split, as ``(x, y, yaw)`` poses on the table (z is implied).

    Attributes:
        split (str): ``"train"`` or ``"ood"``.
        basket (np.ndarray): ``[N, 3]`` basket poses.
        targets (np.ndarray): ``[N, 2, 3]`` poses of target 0 (the cube) and target 1 (the cylinder).
        clutter (np.ndarray): ``[N, C, 3]`` poses of the clutter boxes, in ``CLUTTER_HALF_SIZES`` order.
    """

    split: str
    basket: np.ndarray
    targets: np.ndarray
    clutter: np.ndarray

    def __len__(self) -> int:
        return len(self.basket)


def check_scene_id(scene_id) -> None:
    """Raise ``ValueError`` unless ``scene_id`` is ``None`` or an integer (``3.7`` would read
    scene 3, ``True`` scene 1).

    Examples:
        >>> check_scene_id(3); check_scene_id(None)
        >>> check_scene_id(3.7)
        Traceback (most recent call last):
        ...
        ValueError: scene_id must be None or an integer, got 3.7
    """
    if scene_id is not None and (
        isinstance(scene_id, bool) or not isinstance(scene_id, int | np.integer)
    ):
        raise ValueError(f"scene_id must be None or an integer, got {scene_id!r}")


def _check_split(split: str, allowed) -> None:
    if split not in allowed:
        raise ValueError(f"split must be one of {tuple(allowed)}, got {split!r}")


def _uniform(rng: np.random.Generator, box) -> np.ndarray:
    return np.array([rng.uniform(lo, hi) for lo, hi in box])


def _target_xy(rng: np.random.Generator, split: str, target: int) -> np.ndarray | None:
    """A draw of target ``target``'s ``(x, y)`` in ``split`` (None: rejected, draw again)."""
    if split in HELD_OUT_GOALS:
        places = HELD_OUT_GOALS[split][target]
        centre = np.asarray(places[rng.integers(len(places))])
        radius, angle = GOAL_JITTER * math.sqrt(rng.uniform()), rng.uniform(-math.pi, math.pi)
        return centre + radius * np.array([math.cos(angle), math.sin(angle)])
    xy = _uniform(rng, _TARGET_REGION)
    if split == "train" and any(
        np.linalg.norm(xy - np.asarray(p)) < _TRAIN_GOAL_CLEARANCE for p in _PLACES.values()
    ):
        return None
    return xy


def _sample_tabletop_scene(rng: np.random.Generator, split: str):
    (bx_lo, bx_hi), (by_lo, by_hi) = _BASKET_REGION[split]
    while True:
        by = rng.uniform(by_lo, by_hi) * rng.choice([-1.0, 1.0])
        basket = np.array([rng.uniform(bx_lo, bx_hi), by, rng.uniform(-math.pi / 4, math.pi / 4)])
        targets = []
        for _ in range(200):
            xy = _target_xy(rng, split, len(targets))
            if xy is None:
                continue
            if np.linalg.norm(xy - basket[:2]) < _BASKET_RADIUS + TARGET_RADIUS + 0.06:
                continue
            if any(np.linalg.norm(xy - t[:2]) < 0.12 for t in targets):
                continue
            targets.append(np.array([*xy, rng.uniform(-math.pi, math.pi)]))
            if len(targets) == 2:
                break
        if len(targets) < 2:
            continue
        clutter = []
        for i, half in enumerate(CLUTTER_HALF_SIZES):
            rc = math.hypot(half[0], half[1])
            anchor = targets[i % 2][:2]
            for _ in range(300):
                angle = rng.uniform(-math.pi, math.pi)
                dist = rng.uniform(rc + TARGET_RADIUS + _FINGER_CLEARANCE, rc + 0.16)
                xy = anchor + dist * np.array([math.cos(angle), math.sin(angle)])
                (cx_lo, cx_hi), (cy_lo, cy_hi) = _CLUTTER_REGION
                if not (cx_lo <= xy[0] <= cx_hi and cy_lo <= xy[1] <= cy_hi):
                    continue
                if any(
                    np.linalg.norm(xy - t[:2]) < rc + TARGET_RADIUS + _FINGER_CLEARANCE
                    for t in targets
                ):
                    continue
                if np.linalg.norm(xy - basket[:2]) < rc + _BASKET_RADIUS + 0.02:
                    continue
                if any(
                    np.linalg.norm(xy - c[:2]) < rc + math.hypot(*CLUTTER_HALF_SIZES[j][:2]) + 0.01
                    for j, c in enumerate(clutter)
                ):
                    continue
                clutter.append(np.array([*xy, rng.uniform(-math.pi, math.pi)]))
                break
            else:
                break
        if len(clutter) == len(CLUTTER_HALF_SIZES):
            return basket, np.stack(targets), np.stack(clutter)


@cache
def _tabletop_scene_set(split: str) -> TabletopSceneSet:
    rng = np.random.default_rng(_TABLETOP_SEEDS[split])
    scenes = [_sample_tabletop_scene(rng, split) for _ in range(TABLETOP_NUM_SCENES[split])]
    basket, targets, clutter = (np.stack(parts) for parts in zip(*scenes, strict=True))
    for array in (basket, targets, clutter):
        array.setflags(write=False)
    return TabletopSceneSet(split, basket, targets, clutter)


def tabletop_scene_set(split: str) -> TabletopSceneSet:
    """The arrangements of a ``SequentialPickPlace-v1`` split (generated once, then cached, read-only).

    Args:
        split (str): ``"train"`` (100 scenes), ``"val"``, ``"test"`` or ``"ood"`` (20 scenes each).

    Examples:
        >>> s = tabletop_scene_set("ood")
        >>> len(s), s.targets.shape, s.clutter.shape
        (20, (20, 2, 3), (20, 3, 3))
        >>> bool((abs(s.basket[:, 1]) <= 0.07).all())
        True
    """
    _check_split(split, TABLETOP_NUM_SCENES)
    return _tabletop_scene_set(split)


def nearest_training_goal(split: str) -> np.ndarray:
    """Per scene of ``split`` and target, the distance (m) to the nearest training goal of the same
    target: ``[N, 2]`` (for the cube and the cylinder). At least ``NOVEL_GOAL_DISTANCE`` for the
    ``val`` and ``test`` splits.

    Examples:
        >>> bool((nearest_training_goal("test") >= NOVEL_GOAL_DISTANCE).all())
        True
    """
    train = tabletop_scene_set("train").targets[:, :, :2]
    goals = tabletop_scene_set(split).targets[:, :, :2]
    dist = np.linalg.norm(goals[:, None] - train[None], axis=-1)  # [N, 100, 2]
    if split == "train":  # a scene's own goals do not count
        dist[np.arange(len(goals)), np.arange(len(goals))] = np.inf
    return dist.min(axis=1)


# --------------------------------------------------------------------------------------------- #
# Room
# --------------------------------------------------------------------------------------------- #
ROOM_HALF_EXTENT = (3.0, 3.0)
"""Half size of the free floor of the room (m); walls stand just outside it."""

NUM_START_POSES = 8
"""Robot start poses per room layout."""


@dataclass(frozen=True)
class FurnitureSpec:
    """One piece of the room's furniture kit.

    Attributes:
        name (str): actor (and segmentation) name.
        kind (str): ``"table"``, ``"counter"`` or ``"shelf"``.
        half_size (tuple[float, float]): half depth (local x, the front is +x) and half width (local y), m.
        height (float): height of the top surface (m).
        holds_target (bool): whether the target may be placed on its top.
    """

    name: str
    kind: str
    half_size: tuple[float, float]
    height: float
    holds_target: bool


FURNITURE = (
    FurnitureSpec("dining table", "table", (0.4, 0.6), 0.74, True),
    FurnitureSpec("side table", "table", (0.25, 0.25), 0.6, True),
    FurnitureSpec("kitchen counter", "counter", (0.3, 0.8), 0.9, True),
    FurnitureSpec("bookshelf", "shelf", (0.18, 0.45), 1.2, False),
)
"""The furniture kit every room layout arranges (the order of ``RoomLayout.furniture``)."""

ROOM_SPLITS = {"train": (0,), "ood": (1,), "pretrain": tuple(range(2, 18))}
"""Layout ids per split of ``OutOfViewPick-v1``."""

TARGET_HALF_SIZE = 0.02
"""Half size of the target cube (m)."""

_ROOM_SEED = 5_000
_WALL_GAP = 0.03
_ROBOT_CLEARANCE = 0.5  # base radius (about 0.3 m) plus margin
_MIN_START_DISTANCE = 2.2
_START_YAW_SPREAD = 1.0  # start yaw = bearing to the target + pi + U(-spread, spread)
_GRID = 0.1


@dataclass(frozen=True)
class RoomLayout:
    """One arrangement of the furniture kit, the target's place and the robot start poses.

    Attributes:
        layout_id (int): the layout (and ``scene_id``) number.
        furniture (np.ndarray): ``[F, 3]`` ``(x, y, yaw)`` of each piece of ``FURNITURE``.
        target_furniture (int): index of the piece that holds the target.
        target (np.ndarray): ``[4]`` target cube centre ``(x, y, z)`` and yaw.
        start_poses (np.ndarray): ``[K, 3]`` robot base poses ``(x, y, yaw)``.
    """

    layout_id: int
    furniture: np.ndarray
    target_furniture: int
    target: np.ndarray
    start_poses: np.ndarray

    def footprints(self) -> np.ndarray:
        """Axis-aligned footprints ``[F, 4]`` (x_min, y_min, x_max, y_max) of the furniture (yaws are multiples of pi/2).

        Examples:
            >>> room_layout(0).footprints().shape
            (4, 4)
        """
        return _footprints(self.furniture)

    def front_normal(self) -> np.ndarray:
        """Unit vector ``[2]`` pointing out of the front face of the target's furniture (the approach side)."""
        yaw = self.furniture[self.target_furniture, 2]
        return np.array([math.cos(yaw), math.sin(yaw)])

    def occupancy(self, inflate: float, resolution: float = _GRID) -> tuple[np.ndarray, float]:
        """Occupancy grid of the room floor: True where a disc of radius ``inflate`` would hit furniture or walls.

        Args:
            inflate (float): clearance radius (m), e.g. the robot base radius plus a margin.
            resolution (float, optional): cell size (m). Defaults to ``0.1``.

        Returns:
            tuple[np.ndarray, float]: the ``[nx, ny]`` bool grid, cell ``(i, j)`` centred at
            ``(-hx + (i + 0.5) * resolution, -hy + (j + 0.5) * resolution)``, and the resolution.
        """
        return _occupancy(self.footprints(), inflate, resolution), resolution


def _footprints(furniture: np.ndarray) -> np.ndarray:
    boxes = []
    for spec, (x, y, yaw) in zip(FURNITURE, furniture, strict=True):
        hx, hy = spec.half_size
        c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
        ex, ey = c * hx + s * hy, s * hx + c * hy
        boxes.append((x - ex, y - ey, x + ex, y + ey))
    return np.array(boxes)


def _occupancy(boxes: np.ndarray, inflate: float, resolution: float) -> np.ndarray:
    hx, hy = ROOM_HALF_EXTENT
    xs = -hx + (np.arange(round(2 * hx / resolution)) + 0.5) * resolution
    ys = -hy + (np.arange(round(2 * hy / resolution)) + 0.5) * resolution
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    occ = (np.abs(gx) > hx - inflate) | (np.abs(gy) > hy - inflate)
    for x0, y0, x1, y1 in boxes:
        dx = np.maximum(np.maximum(x0 - gx, gx - x1), 0.0)
        dy = np.maximum(np.maximum(y0 - gy, gy - y1), 0.0)
        occ |= np.hypot(dx, dy) < inflate
    return occ


def _cell(xy: np.ndarray, resolution: float) -> tuple[int, int]:
    hx, hy = ROOM_HALF_EXTENT
    return int((xy[0] + hx) // resolution), int((xy[1] + hy) // resolution)


def _connected(occ: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> bool:
    if occ[start] or occ[goal]:
        return False
    seen = np.zeros_like(occ)
    seen[start] = True
    queue = deque([start])
    while queue:
        i, j = queue.popleft()
        if (i, j) == goal:
            return True
        for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            n = (i + di, j + dj)
            if 0 <= n[0] < occ.shape[0] and 0 <= n[1] < occ.shape[1] and not (occ[n] or seen[n]):
                seen[n] = True
                queue.append(n)
    return False


def _against_wall(rng: np.random.Generator, spec: FurnitureSpec) -> np.ndarray:
    # wall side: the piece's back touches it and its front (+x local) faces the room centre.
    side = rng.integers(4)
    yaw = (math.pi, 0.0, -math.pi / 2, math.pi / 2)[side]
    hx, hy = spec.half_size
    room = ROOM_HALF_EXTENT[0] if side < 2 else ROOM_HALF_EXTENT[1]
    along = rng.uniform(-(room - hy - 0.1), room - hy - 0.1)
    depth = room - hx - _WALL_GAP
    x, y = [(depth, along), (-depth, along), (along, depth), (along, -depth)][side]
    return np.array([x, y, yaw])


def _free_standing(rng: np.random.Generator, spec: FurnitureSpec) -> np.ndarray:
    yaw = rng.integers(4) * math.pi / 2
    lim = np.array(ROOM_HALF_EXTENT) - max(spec.half_size) - 1.0
    return np.array([*rng.uniform(-lim, lim), yaw])


def _boxes_apart(a: np.ndarray, b: np.ndarray, gap: float) -> bool:
    return bool(
        a[0] - b[2] >= gap or b[0] - a[2] >= gap or a[1] - b[3] >= gap or b[1] - a[3] >= gap
    )


def _sample_room_layout(
    rng: np.random.Generator, layout_id: int, target_choice: int | None
) -> RoomLayout:
    target_pieces = [i for i, f in enumerate(FURNITURE) if f.holds_target]
    while True:
        furniture = []
        for i, spec in enumerate(FURNITURE):
            # the dining table stands free in half of the layouts: an obstacle on the way
            free = i == 0 and rng.random() < 0.5
            pose = _free_standing(rng, spec) if free else _against_wall(rng, spec)
            furniture.append(pose)
        furniture = np.stack(furniture)
        boxes = _footprints(furniture)
        # pieces at least a robot's width apart, so every front stays reachable
        if not all(
            _boxes_apart(boxes[i], boxes[j], 1.0)
            for i in range(len(boxes))
            for j in range(i + 1, len(boxes))
        ):
            continue
        t_idx = (
            target_pieces[rng.integers(len(target_pieces))]
            if target_choice is None
            else target_choice
        )
        spec = FURNITURE[t_idx]
        x, y, yaw = furniture[t_idx]
        local = np.array(
            [spec.half_size[0] - 0.12, rng.uniform(-1, 1) * (spec.half_size[1] - 0.15)]
        )
        c, s = math.cos(yaw), math.sin(yaw)
        target_xy = np.array([x + c * local[0] - s * local[1], y + s * local[0] + c * local[1]])
        target = np.array(
            [*target_xy, spec.height + TARGET_HALF_SIZE, rng.uniform(-math.pi, math.pi)]
        )
        occ = _occupancy(boxes, _ROBOT_CLEARANCE, _GRID)
        approach = target_xy + 0.6 * np.array([c, s])
        goal = _cell(approach, _GRID)
        starts = []
        for _ in range(2000):
            xy = rng.uniform(-np.array(ROOM_HALF_EXTENT), np.array(ROOM_HALF_EXTENT))
            if np.linalg.norm(xy - target_xy) < _MIN_START_DISTANCE:
                continue
            if any(np.linalg.norm(xy - p[:2]) < 0.8 for p in starts):
                continue
            if not _connected(occ, _cell(xy, _GRID), goal):
                continue
            bearing = math.atan2(*(target_xy - xy)[::-1])
            yaw0 = bearing + math.pi + rng.uniform(-_START_YAW_SPREAD, _START_YAW_SPREAD)
            starts.append(np.array([*xy, math.atan2(math.sin(yaw0), math.cos(yaw0))]))
            if len(starts) == NUM_START_POSES:
                break
        if len(starts) == NUM_START_POSES:
            return RoomLayout(layout_id, furniture, t_idx, target, np.stack(starts))


@cache
def room_layout(layout_id: int) -> RoomLayout:
    """The room layout ``layout_id`` (generated once from a fixed seed, then cached).

    Layout 0 (train) puts the target on the dining table and layout 1 (OOD) on the kitchen counter;
    the pre-training layouts 2 and up draw the target's furniture at random.

    Args:
        layout_id (int): an id in ``ROOM_SPLITS`` (0 to 17).

    Examples:
        >>> lay = room_layout(0)
        >>> lay.furniture.shape, lay.start_poses.shape, int(lay.target_furniture)
        ((4, 3), (8, 3), 0)
    """
    all_ids = sorted(i for ids in ROOM_SPLITS.values() for i in ids)
    if layout_id not in all_ids:
        raise ValueError(f"layout_id must be one of {all_ids[0]}..{all_ids[-1]}, got {layout_id!r}")
    rng = np.random.default_rng(_ROOM_SEED + int(layout_id))
    target_choice = {0: 0, 1: 2}.get(int(layout_id))
    return _sample_room_layout(rng, int(layout_id), target_choice)


def room_split_ids(split: str) -> tuple[int, ...]:
    """Layout ids of a room split: ``"train"`` -> ``(0,)``, ``"ood"`` -> ``(1,)``, ``"pretrain"`` -> 2..17.

    Examples:
        >>> room_split_ids("ood")
        (1,)
    """
    _check_split(split, ROOM_SPLITS)
    return ROOM_SPLITS[split]


# --------------------------------------------------------------------------------------------- #
# Scene ids by task
# --------------------------------------------------------------------------------------------- #
