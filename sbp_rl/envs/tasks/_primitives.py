"""Scene builders made from primitive shapes (boxes, cylinders), shared by the sbp-rl tasks.

Every builder returns one ManiSkill :class:`~mani_skill.utils.structs.actor.Actor` (batched over the
parallel sub-scenes) whose frame sits at the centre of its footprint on the floor (or, for objects, at
their centre), with +z up. Furniture faces +x in its own frame: the open side of a shelf and the side a
robot should approach from. Builders take ``body_type`` so that pieces moved per episode can be
``"kinematic"`` (GPU simulation cannot move ``"static"`` bodies after the scene is set up).

Names matter: the actor name is what ``env.segmentation_id_map`` reports for a pixel, and the oracle
map encoder embeds those names as text. Give every actor a short noun phrase ("red cube", "basket").
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import sapien
import sapien.render
import torch
from mani_skill.envs.scene import ManiSkillScene
from mani_skill.utils.structs.actor import Actor
from mani_skill.utils.structs.link import Link

__all__ = [
    "build_basket",
    "build_counter",
    "build_room_walls",
    "build_shelf",
    "build_table",
    "build_upright_cylinder",
    "hide_link_visual",
    "yaw_to_quat",
]

_BODY_TYPES = ("dynamic", "kinematic", "static")


def yaw_to_quat(yaw: torch.Tensor) -> torch.Tensor:
    """Quaternions (w, x, y, z) of rotations by ``yaw`` radians about +z, batched.

    Args:
        yaw (torch.Tensor): angle(s) in radians, any shape.

    Returns:
        torch.Tensor: shape ``(*yaw.shape, 4)``, on ``yaw``'s device.

    Examples:
        >>> q = yaw_to_quat(torch.tensor([0.0, torch.pi / 2]))
        >>> torch.allclose(q, torch.tensor([[1.0, 0, 0, 0], [0.5**0.5, 0, 0, 0.5**0.5]]))
        True
    """
    zeros = torch.zeros_like(yaw)
    return torch.stack([torch.cos(yaw / 2), zeros, zeros, torch.sin(yaw / 2)], dim=-1)


def _material(color: Sequence[float]) -> sapien.render.RenderMaterial:
    if len(color) not in (3, 4):
        raise ValueError(f"color must have 3 or 4 entries (RGB[A] in [0, 1]), got {color!r}")
    rgba = [*color, 1.0] if len(color) == 3 else list(color)
    return sapien.render.RenderMaterial(base_color=rgba)


def _add_box(builder, center, half_size, material, collision: bool = True) -> None:
    pose = sapien.Pose(p=list(map(float, center)))
    half_size = [float(h) for h in half_size]
    if collision:
        builder.add_box_collision(pose=pose, half_size=half_size)
    builder.add_box_visual(pose=pose, half_size=half_size, material=material)


def _build(builder, name: str, body_type: str, initial_pose: sapien.Pose | None) -> Actor:
    if body_type not in _BODY_TYPES:
        raise ValueError(f"body_type must be one of {_BODY_TYPES}, got {body_type!r}")
    builder.initial_pose = initial_pose if initial_pose is not None else sapien.Pose()
    if body_type == "dynamic":
        return builder.build(name=name)
    if body_type == "kinematic":
        return builder.build_kinematic(name=name)
    return builder.build_static(name=name)


def _check_positive(name: str, values: Sequence[float]) -> None:
    if any(v <= 0 for v in values):
        raise ValueError(f"{name} must be positive, got {tuple(values)}")


def build_upright_cylinder(
    scene: ManiSkillScene,
    radius: float,
    half_height: float,
    color: Sequence[float],
    name: str,
    body_type: str = "dynamic",
    initial_pose: sapien.Pose | None = None,
) -> Actor:
    """A cylinder standing on its base: its axis is the actor's +z axis (SAPIEN's own is +x).

    Args:
        scene (ManiSkillScene): the scene to build into.
        radius (float): cylinder radius in metres.
        half_height (float): half of the cylinder height in metres.
        color (Sequence[float]): RGB or RGBA in [0, 1].
        name (str): actor name (a noun phrase, e.g. ``"blue cylinder"``).
        body_type (str, optional): ``"dynamic"``, ``"kinematic"`` or ``"static"``. Defaults to ``"dynamic"``.
        initial_pose (sapien.Pose, optional): pose at build time. Defaults to the origin.
    """
    _check_positive("radius and half_height", (radius, half_height))
    builder = scene.create_actor_builder()
    upright = sapien.Pose(q=[np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0])
    builder.add_cylinder_collision(pose=upright, radius=radius, half_length=half_height)
    builder.add_cylinder_visual(
        pose=upright, radius=radius, half_length=half_height, material=_material(color)
    )
    return _build(builder, name, body_type, initial_pose)


def build_basket(
    scene: ManiSkillScene,
    name: str = "basket",
    inner_half_size: tuple[float, float] = (0.08, 0.08),
    wall_height: float = 0.06,
    wall_thickness: float = 0.008,
    color: Sequence[float] = (0.55, 0.35, 0.18),
    body_type: str = "kinematic",
    initial_pose: sapien.Pose | None = None,
) -> Actor:
    """An open box (floor and four walls); its frame is at the centre of the floor's underside.

    The interior spans ``[-inner_half_size, inner_half_size]`` in x and y and
    ``[wall_thickness, wall_height]`` in z, in the basket frame.

    Args:
        scene (ManiSkillScene): the scene to build into.
        name (str, optional): actor name. Defaults to ``"basket"``.
        inner_half_size (tuple[float, float], optional): half extents of the interior in x and y (m).
            Defaults to ``(0.08, 0.08)``.
        wall_height (float, optional): height of the rim above the floor's underside (m). Defaults to ``0.06``.
        wall_thickness (float, optional): thickness of walls and floor (m). Defaults to ``0.008``.
        color (Sequence[float], optional): RGB(A). Defaults to a wicker brown.
        body_type (str, optional): Defaults to ``"kinematic"``.
        initial_pose (sapien.Pose, optional): Defaults to the origin.
    """
    hx, hy = inner_half_size
    t = wall_thickness
    _check_positive("inner_half_size, wall_height and wall_thickness", (hx, hy, wall_height, t))
    if wall_height <= t:
        raise ValueError(f"wall_height ({wall_height}) must exceed wall_thickness ({t})")
    builder = scene.create_actor_builder()
    mat = _material(color)
    h = wall_height / 2
    _add_box(builder, (0, 0, t / 2), (hx + t, hy + t, t / 2), mat)
    for sx in (-1, 1):
        _add_box(builder, (sx * (hx + t / 2), 0, h), (t / 2, hy + t, h), mat)
    for sy in (-1, 1):
        _add_box(builder, (0, sy * (hy + t / 2), h), (hx, t / 2, h), mat)
    return _build(builder, name, body_type, initial_pose)


def build_table(
    scene: ManiSkillScene,
    name: str,
    top_half_size: tuple[float, float],
    height: float,
    color: Sequence[float] = (0.62, 0.45, 0.3),
    top_thickness: float = 0.04,
    leg_half_width: float = 0.025,
    body_type: str = "kinematic",
    initial_pose: sapien.Pose | None = None,
) -> Actor:
    """A four-legged table whose top surface is at ``height``.

    Args:
        scene (ManiSkillScene): the scene to build into.
        name (str): actor name (e.g. ``"dining table"``).
        top_half_size (tuple[float, float]): half extents of the top in x and y (m).
        height (float): height of the top surface above the floor (m).
        color (Sequence[float], optional): RGB(A). Defaults to a wood brown.
        top_thickness (float, optional): Defaults to ``0.04``.
        leg_half_width (float, optional): Defaults to ``0.025``.
        body_type (str, optional): Defaults to ``"kinematic"``.
        initial_pose (sapien.Pose, optional): Defaults to the origin.
    """
    hx, hy = top_half_size
    _check_positive("top_half_size and height", (hx, hy, height))
    if height <= top_thickness:
        raise ValueError(f"height ({height}) must exceed top_thickness ({top_thickness})")
    builder = scene.create_actor_builder()
    mat = _material(color)
    _add_box(builder, (0, 0, height - top_thickness / 2), (hx, hy, top_thickness / 2), mat)
    leg_h = (height - top_thickness) / 2
    lx, ly = hx - 2 * leg_half_width, hy - 2 * leg_half_width
    for sx in (-1, 1):
        for sy in (-1, 1):
            _add_box(
                builder, (sx * lx, sy * ly, leg_h), (leg_half_width, leg_half_width, leg_h), mat
            )
    return _build(builder, name, body_type, initial_pose)


def build_counter(
    scene: ManiSkillScene,
    name: str,
    half_size: tuple[float, float],
    height: float,
    color: Sequence[float] = (0.85, 0.85, 0.82),
    top_color: Sequence[float] = (0.25, 0.25, 0.28),
    body_type: str = "kinematic",
    initial_pose: sapien.Pose | None = None,
) -> Actor:
    """A solid kitchen counter (a cabinet block with a darker worktop) of the given height.

    Args:
        scene (ManiSkillScene): the scene to build into.
        name (str): actor name (e.g. ``"kitchen counter"``).
        half_size (tuple[float, float]): half extents of the footprint in x and y (m).
        height (float): height of the worktop surface (m).
        color (Sequence[float], optional): cabinet RGB(A). Defaults to off-white.
        top_color (Sequence[float], optional): worktop RGB(A). Defaults to dark grey.
        body_type (str, optional): Defaults to ``"kinematic"``.
        initial_pose (sapien.Pose, optional): Defaults to the origin.
    """
    hx, hy = half_size
    _check_positive("half_size and height", (hx, hy, height))
    top = min(0.03, height / 4)
    builder = scene.create_actor_builder()
    _add_box(builder, (0, 0, (height - top) / 2), (hx, hy, (height - top) / 2), _material(color))
    _add_box(
        builder, (0, 0, height - top / 2), (hx + 0.01, hy + 0.01, top / 2), _material(top_color)
    )
    return _build(builder, name, body_type, initial_pose)


def build_shelf(
    scene: ManiSkillScene,
    name: str,
    half_size: tuple[float, float],
    height: float,
    board_heights: Sequence[float] = (0.05, 0.45),
    thickness: float = 0.02,
    color: Sequence[float] = (0.45, 0.3, 0.2),
    body_type: str = "kinematic",
    initial_pose: sapien.Pose | None = None,
) -> Actor:
    """An open shelf: two side panels, a back panel (at -x), boards at ``board_heights`` and a top at ``height``.

    Args:
        scene (ManiSkillScene): the scene to build into.
        name (str): actor name (e.g. ``"bookshelf"``).
        half_size (tuple[float, float]): half depth (x) and half width (y) of the footprint (m).
        height (float): height of the top surface (m).
        board_heights (Sequence[float], optional): heights of the inner boards' upper faces (m).
            Defaults to ``(0.05, 0.45)``.
        thickness (float, optional): panel thickness (m). Defaults to ``0.02``.
        color (Sequence[float], optional): RGB(A). Defaults to a dark wood.
        body_type (str, optional): Defaults to ``"kinematic"``.
        initial_pose (sapien.Pose, optional): Defaults to the origin.
    """
    hx, hy = half_size
    t = thickness
    _check_positive("half_size, height and thickness", (hx, hy, height, t))
    if any(not (t <= b < height - t) for b in board_heights):
        raise ValueError(
            f"board_heights must lie in [{t}, {height - t}), got {tuple(board_heights)}"
        )
    builder = scene.create_actor_builder()
    mat = _material(color)
    for sy in (-1, 1):
        _add_box(builder, (0, sy * (hy - t / 2), height / 2), (hx, t / 2, height / 2), mat)
    _add_box(builder, (-hx + t / 2, 0, height / 2), (t / 2, hy - t, height / 2), mat)
    for b in (*board_heights, height):
        _add_box(builder, (0, 0, b - t / 2), (hx, hy - t, t / 2), mat)
    return _build(builder, name, body_type, initial_pose)


def build_room_walls(
    scene: ManiSkillScene,
    half_extent: tuple[float, float],
    height: float = 1.5,
    thickness: float = 0.1,
    color: Sequence[float] = (0.82, 0.8, 0.74),
    names: Sequence[str] = ("north wall", "south wall", "east wall", "west wall"),
) -> list[Actor]:
    """Four static walls enclosing ``[-hx, hx] x [-hy, hy]`` (their inner faces lie on that rectangle).

    Args:
        scene (ManiSkillScene): the scene to build into.
        half_extent (tuple[float, float]): half size of the free floor in x and y (m).
        height (float, optional): wall height (m). Defaults to ``1.5``.
        thickness (float, optional): wall thickness (m). Defaults to ``0.1``.
        color (Sequence[float], optional): RGB(A). Defaults to a warm white.
        names (Sequence[str], optional): names of the walls at +x, -x, +y, -y.
    """
    hx, hy = half_extent
    _check_positive("half_extent, height and thickness", (hx, hy, height, thickness))
    if len(names) != 4:
        raise ValueError(f"names must hold 4 wall names (+x, -x, +y, -y), got {len(names)}")
    t = thickness / 2
    specs = [
        ((hx + t, 0), (t, hy + thickness, height / 2)),
        ((-hx - t, 0), (t, hy + thickness, height / 2)),
        ((0, hy + t), (hx, t, height / 2)),
        ((0, -hy - t), (hx, t, height / 2)),
    ]
    walls = []
    mat = _material(color)
    for name, ((x, y), half) in zip(names, specs, strict=True):
        builder = scene.create_actor_builder()
        _add_box(builder, (0, 0, 0), half, mat)
        walls.append(_build(builder, name, "static", sapien.Pose(p=[x, y, height / 2])))
    return walls


def hide_link_visual(link: Link) -> None:
    """Make a robot link invisible to every camera (its collision shapes are untouched).

    ManiSkill's ``_hidden_objects`` cannot hold links, so this sets the visibility of the link's render
    bodies to 0 in all sub-scenes. Call it again after each reconfiguration (the bodies are rebuilt).

    Args:
        link (Link): e.g. ``env.agent.robot.links_map["camera_link"]``.
    """
    for obj in link._objs:
        body = obj.entity.find_component_by_type(sapien.render.RenderBodyComponent)
        if body is not None:
            body.visibility = 0.0
