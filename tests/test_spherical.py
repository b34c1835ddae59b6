"""The spherical geometry every panorama path shares: pixel <-> direction, yaw, cube faces."""

import math

import numpy as np
import pytest

from photocal.data.render import FACES
from photocal.spherical import (
    cube_to_equirect,
    direction,
    equirect_grid,
    equirect_pixel,
    lonlat,
    yaw_matrix,
)


def test_direction_and_lonlat_are_inverse():
    rng = np.random.default_rng(0)
    lon, lat = rng.uniform(-math.pi, math.pi, 500), rng.uniform(-1.5, 1.5, 500)
    d = direction(lon, lat)
    assert np.allclose(np.linalg.norm(d, axis=-1), 1.0)
    back = lonlat(d)
    assert np.allclose(back[0], lon) and np.allclose(back[1], lat)


def test_pixel_centres_map_back_to_their_pixels():
    lon, lat = equirect_grid(64, 32)
    col, row = equirect_pixel(lon, lat, 64, 32)
    assert np.allclose(col, np.arange(64)[None]) and np.allclose(row, np.arange(32)[:, None])


@pytest.mark.parametrize("yaw", [0.3, -2.0, math.pi])
def test_yaw_turns_longitude_and_keeps_latitude(yaw):
    d = direction(0.0, 0.4) @ yaw_matrix(yaw).T
    lon, lat = lonlat(d)
    assert math.isclose(float(lat), 0.4)
    assert math.isclose(math.cos(float(lon) - yaw), 1.0)


def test_cube_faces_land_where_they_look():
    """Each face painted its own value appears around its forward direction."""
    frames = FACES  # the renderer's six faces
    faces = [np.full((16, 16, 1), float(i), np.float32) for i in range(6)]
    eq = cube_to_equirect(faces, frames, 128)
    for i, (forward, _) in enumerate(frames):
        lon, lat = lonlat(np.asarray(forward, float))
        col, row = equirect_pixel(lon, lat, 128, 64)
        c, r = int(np.clip(round(float(col)), 0, 127)), int(np.clip(round(float(row)), 0, 63))
        assert eq[r, c, 0] == i
