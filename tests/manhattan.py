"""Synthetic line drawings of a Manhattan world seen by a known camera (test helper)."""

from __future__ import annotations

import cv2
import numpy as np

from photocal.camera import Camera


def manhattan_image(
    cam: Camera,
    seed: int = 0,
    n: int = 120,
    yaw_deg: float = 35.0,
    directions: tuple[int, ...] = (0, 1, 2),
    between_deg: float = 90.0,
) -> np.ndarray:
    """Dark segments along three directions (0 and 2 horizontal, turned ``yaw_deg`` about the
    world's up and ``between_deg`` apart, orthogonal by default; 1 up; ``directions`` picks
    which) on a light background, as ``cam`` sees them."""
    rng = np.random.default_rng(seed)
    img = np.full((cam.height, cam.width, 3), 200, np.uint8)
    forward = cam.pixels_to_world(np.array([[cam.width / 2, cam.height / 2]]))[0]
    drawn = 0
    for _ in range(n * 20):
        if drawn >= n:
            break
        centre = forward * rng.uniform(4, 12) + rng.normal(0, 3, 3)
        yaw = np.radians(yaw_deg)
        other = yaw + np.radians(between_deg)
        axes = np.array(
            [[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [np.cos(other), 0, np.sin(other)]]
        )
        axis = axes[directions[rng.integers(len(directions))]]
        ends = np.stack([centre - axis * rng.uniform(0.5, 2), centre + axis * rng.uniform(0.5, 2)])
        cam_dirs = ends @ cam.R.T
        if (cam_dirs[:, 2] < 0.5).any():
            continue
        px = cam.world_to_pixels(ends)
        inside = ((px >= 0) & (px < [cam.width, cam.height])).all()
        if not inside:
            continue
        p1, p2 = (tuple(int(round(c)) for c in p) for p in px)
        cv2.line(img, p1, p2, (30, 30, 30), 2, cv2.LINE_AA)
        drawn += 1
    return img
