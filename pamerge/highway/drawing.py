"""Frames drawn by highway-env's own road and vehicle graphics (pygame, off screen), for both ports.

Imports pygame and ``highway_env`` only when called. Works headless: set ``SDL_VIDEODRIVER=dummy`` if
pygame complains about a display.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pamerge.config import ScenarioConfig

__all__ = ["render_road"]


def render_road(road: Any, cfg: ScenarioConfig, width: int = 1000, height: int = 150, scaling: float = 2.5,
                centre: tuple[float, float] | None = None) -> np.ndarray:
    """``road`` (a highway-env ``Road``) drawn as an ``(height, width, 3)`` uint8 RGB image.

    ``scaling`` is px per m and ``centre`` the SUMO-frame point (m, y up) in the middle of the image
    (default: the middle of the highway, one lane below lane 0, which shows the merge road).
    """
    import pygame
    from highway_env.road.graphics import RoadGraphics, WorldSurface

    surface = WorldSurface((width, height), 0, pygame.Surface((width, height)))
    surface.scaling = scaling
    cx, cy = centre if centre is not None else (cfg.highway_length / 2, -cfg.lane_width)
    surface.move_display_window_to(np.array([cx, -cy]))       # highway-env's y points down
    RoadGraphics.display(road, surface)
    RoadGraphics.display_traffic(road, surface, offscreen=True)
    return np.transpose(pygame.surfarray.array3d(surface), (1, 0, 2)).copy()  # (W, H, C) -> (H, W, C)
