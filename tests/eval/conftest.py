"""A small labelled folder of synthetic Manhattan scenes (two scenes, known cameras)."""

import json
import math

import pytest
from manhattan import manhattan_image

from photocal.camera import Camera
from photocal.imageio import write_image

CAMS = [(50, 5, -3), (70, -15, 10), (40, 20, 2), (60, 0, 0), (45, -8, 4), (65, 10, -6)]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    d = tmp_path_factory.mktemp("labelled")
    labels = []
    for i, (v, p, r) in enumerate(CAMS):
        cam = Camera.from_vfov(480, 360, math.radians(v), math.radians(p), math.radians(r))
        name = f"img{i}.png"
        write_image(d / name, manhattan_image(cam, seed=i, yaw_deg=30 + 3 * i))
        labels.append(
            {
                "file": name,
                "vfov_deg": v,
                "pitch_deg": p,
                "roll_deg": r,
                "scene": "a" if i < 3 else "b",
            }
        )
    (d / "labels.json").write_text(json.dumps(labels))
    return d
