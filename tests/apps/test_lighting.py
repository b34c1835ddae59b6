"""Light from the photo: a rendered crop with a sun in view gives the shadow the true light
gives; a dark photo gives a dark object."""

import math

import numpy as np
import pytest

from photocal.apps.insert import insert_object
from photocal.apps.lighting import environment_from_photo, shadow_direction
from photocal.apps.meshes import load_mesh
from photocal.camera import Camera
from photocal.colour import display_encode
from photocal.spherical import direction, equirect_grid

pytest.importorskip("mitsuba")
pytest.importorskip("trimesh")

W, H = 320, 240
SUN = (math.radians(18.0), math.radians(22.0))  # azimuth (right of the view), elevation


def _sunny_panorama(width=1024):
    lon, lat = equirect_grid(width, width // 2)
    d = direction(lon, lat)
    img = np.where(lat[..., None] > 0, np.array([0.25, 0.32, 0.45]), np.array([0.12, 0.11, 0.1]))
    img = img.astype(np.float32)
    img[d @ direction(*SUN) > math.cos(math.radians(1.5))] = 3000.0
    return img


def _crop(pano, cam):
    from photocal.panorama import Panorama, crop_from_panorama

    lin = crop_from_panorama(Panorama(pano, hdr=True, name="sunny"), cam, 0.0)
    return (np.clip(display_encode(lin), 0, 1) * 255 + 0.5).astype(np.uint8)


def test_a_sun_in_view_casts_the_shadow_the_true_light_casts():
    pano = _sunny_panorama()
    cam = Camera.from_vfov(W, H, math.radians(60), math.radians(6), math.radians(0))
    photo = _crop(pano, cam)
    at = (W * 0.45, H * 0.8)
    found = environment_from_photo(photo, cam, ground_at=at)
    assert found.light is not None
    assert math.degrees(math.acos(float(found.light @ direction(*SUN)))) < 2.0
    mesh = load_mesh("cylinder", height=1.0)
    kwargs = {"spp": 16, "camera_height": 1.6}
    true = insert_object(photo, cam, at, mesh, envmap=pano, match_exposure=False, **kwargs)
    mine = insert_object(photo, cam, at, mesh, envmap=found.envmap, match_exposure=False,
                         **kwargs)  # fmt: skip
    (a_true, dark_true), (a_mine, dark_mine) = (
        shadow_direction(photo, true),
        shadow_direction(photo, mine),
    )
    # The sun is ahead and to the right: the shadow falls towards the camera, to the left.
    assert 90 < a_true < 180
    assert abs((a_mine - a_true + 180) % 360 - 180) < 30
    assert 0.5 < dark_mine / dark_true < 2.0  # about as dark


def test_a_dark_photo_gives_a_dark_object_and_no_light():
    rng = np.random.default_rng(0)
    photo = np.full((H, W, 3), 14, np.uint8)
    photo[: H // 2] = 6
    photo += rng.integers(0, 4, photo.shape, dtype=np.uint8)
    cam = Camera.from_vfov(W, H, math.radians(55), math.radians(-5), 0.0)
    at = (W / 2, H * 0.8)
    found = environment_from_photo(photo, cam, ground_at=at)
    assert found.light is None and 0 < found.seen_share < 0.2
    res = insert_object(photo, cam, at, load_mesh("sphere"), envmap=found.envmap,
                        match_exposure=False, spp=16)  # fmt: skip
    obj = res.image[res.mask > 0.9].astype(float)
    assert len(obj) > 50 and obj.mean() < 40  # dark as the street, not a white ball
    sky = insert_object(photo, cam, at, load_mesh("sphere"), spp=16)
    assert obj.mean() < 0.8 * sky.image[sky.mask > 0.9].astype(float).mean() + 5


def test_the_environment_keeps_the_photo_where_it_sees_it():
    pano = _sunny_panorama(1024)[::2, ::2]
    cam = Camera.from_vfov(W, H, math.radians(60), math.radians(6), 0.0)
    photo = _crop(pano, cam)
    env = environment_from_photo(photo, cam, width=512).envmap
    lon, lat = equirect_grid(512, 256)
    ahead = (np.abs(lon) < math.radians(10)) & (np.abs(lat - math.radians(6)) < math.radians(8))
    away = np.abs(lon) > math.radians(120)
    near_sun = (direction(lon, lat) @ direction(*SUN)) > math.cos(math.radians(5))
    truth = pano
    ok = ahead & ~near_sun
    assert np.median(np.abs(env[ok] - truth[ok]) / truth[ok]) < 0.05  # the photo, reprojected
    sky = away & (lat > math.radians(10))
    ground = away & (lat < math.radians(-10))
    assert env[sky].mean() > 2 * env[ground].mean()  # unseen: sky above, ground below


def test_a_sunlit_ground_under_the_same_sky_gives_a_brighter_object():
    # The same sky over a ground three times brighter (lit by a sun behind the camera, which
    # the photo cannot see): the ground's pixel says how much light there is.
    cam = Camera.from_vfov(W, H, math.radians(60), math.radians(-8), 0.0)
    at = (W / 2, H * 0.8)
    mesh = load_mesh("cylinder", height=1.0)
    brightness = []
    for ground in (0.05, 0.15):
        lon, lat = equirect_grid(512, 256)
        pano = np.where(lat[..., None] > 0, np.float32([0.25, 0.32, 0.45]), np.float32(ground))
        photo = _crop(pano.astype(np.float32), cam)
        env = environment_from_photo(photo, cam, ground_at=at).envmap
        res = insert_object(photo, cam, at, mesh, envmap=env, match_exposure=False, spp=16)
        lin = (res.image[res.mask > 0.9].astype(np.float32) / 255) ** 2.2
        brightness.append(float(lin.mean()))
    assert 2.4 < brightness[1] / brightness[0] < 3.6  # three times the light, three times as bright
