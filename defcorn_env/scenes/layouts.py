"""Procedural supports: tables of random size and shelves with 2-3 boards."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from defcorn_env.render.cameras import CameraBounds
from defcorn_env.scenes.spec import BoxSpec, SupportSurface

WOOD = (0.55, 0.42, 0.30, 1.0)
SHELF_WOOD = (0.72, 0.66, 0.58, 1.0)
PEDESTAL = (0.2, 0.2, 0.22, 1.0)


TABLE_CAMERAS = CameraBounds()
SHELF_CAMERAS = CameraBounds(distance=(0.8, 1.15), azimuth_deg=(-55.0, 55.0), elevation_deg=(2.0, 25.0), robot_gap_deg=14.0)
"""Shelf cameras stand lower and more in front, to look into the compartments past the walls."""


@dataclass(frozen=True)
class Layout:
    """A sampled support structure: static boxes, surfaces to place on, robot base, camera aim."""

    boxes: tuple[BoxSpec, ...]
    surfaces: tuple[SupportSurface, ...]
    robot_base: tuple[float, float, float]
    workspace_center: tuple[float, float, float]
    camera_bounds: CameraBounds


def _f(*values) -> tuple[float, ...]:
    return tuple(float(v) for v in values)


def sample_table(rng: np.random.Generator) -> Layout:
    """A table of random size and height whose near edge carries the robot base."""
    height = rng.uniform(0.68, 0.80)
    far_x = rng.uniform(0.85, 1.05)
    near_x = -0.3
    half_y = rng.uniform(0.5, 0.7)
    thick = 0.04
    centre_x = 0.5 * (near_x + far_x)
    half_x = 0.5 * (far_x - near_x)
    colour = _f(*np.clip(np.array(WOOD[:3]) + rng.uniform(-0.08, 0.08, 3), 0, 1), 1.0)
    boxes = [BoxSpec("table_top", _f(centre_x, 0.0, height - thick / 2), _f(half_x, half_y, thick / 2), colour)]
    leg = 0.03
    for i, (sx, sy) in enumerate([(-1, -1), (-1, 1), (1, -1), (1, 1)]):
        pos = _f(centre_x + sx * (half_x - leg), sy * (half_y - leg), (height - thick) / 2)
        boxes.append(BoxSpec(f"table_leg{i}", pos, _f(leg, leg, (height - thick) / 2), colour))
    reach_x = (0.33, min(0.75, far_x - 0.08))
    surface = SupportSurface(height, _f(reach_x[0], -0.32), _f(reach_x[1], 0.32), clearance=1.0)
    return Layout(tuple(boxes), (surface,), _f(0.0, 0.0, height), _f(0.55, 0.0, height + 0.06), TABLE_CAMERAS)


def sample_shelf(rng: np.random.Generator) -> Layout:
    """A shelf in front of the robot (on a pedestal) with 2-3 boards, side walls, back and top."""
    base_height = rng.uniform(0.35, 0.45)
    front_x = rng.uniform(0.42, 0.55)
    depth = rng.uniform(0.30, 0.40)
    half_w = rng.uniform(0.35, 0.5)
    thick = 0.02
    num_boards = int(rng.integers(2, 4))
    first = base_height + rng.uniform(-0.05, 0.10)
    spacing = rng.uniform(0.27, 0.34)
    tops = first + spacing * np.arange(num_boards)
    colour = _f(*np.clip(np.array(SHELF_WOOD[:3]) + rng.uniform(-0.08, 0.08, 3), 0, 1), 1.0)
    cx = front_x + depth / 2
    roof = tops[-1] + spacing
    boxes = [BoxSpec("pedestal", _f(0.0, 0.0, base_height / 2), _f(0.12, 0.12, base_height / 2), PEDESTAL)]
    for i, top in enumerate(tops):
        boxes.append(BoxSpec(f"shelf_board{i}", _f(cx, 0.0, top - thick / 2), _f(depth / 2, half_w, thick / 2), colour))
    boxes.append(BoxSpec("shelf_roof", _f(cx, 0.0, roof + thick / 2), _f(depth / 2, half_w + thick, thick / 2), colour))
    for side, sy in (("left", 1), ("right", -1)):
        boxes.append(BoxSpec(f"shelf_{side}", _f(cx, sy * (half_w + thick / 2), roof / 2), _f(depth / 2, thick / 2, roof / 2), colour))
    boxes.append(BoxSpec("shelf_back", _f(front_x + depth + thick / 2, 0.0, roof / 2), _f(thick / 2, half_w + thick, roof / 2), colour))
    margin = 0.04
    surfaces = tuple(
        SupportSurface(float(top), _f(front_x + margin, -half_w + margin), _f(front_x + depth - margin, half_w - margin),
                       clearance=float(spacing - thick))
        for top in tops
    )
    centre = _f(cx - 0.05, 0.0, float(tops.mean()) + 0.08)
    return Layout(tuple(boxes), surfaces, _f(0.0, 0.0, base_height), centre, SHELF_CAMERAS)


LAYOUTS = {"table": sample_table, "shelf": sample_shelf}
