import json
from pathlib import Path

import numpy as np
import pytest

FIXTURES = Path(__file__).parent / "fixtures"


@pytest.fixture
def two_colour_pano():
    """Sky (1.0) above latitude 0, ground (0.0) below, 1024x512, display-referred."""
    from photocal.panorama import Panorama

    img = np.zeros((512, 1024, 3), np.float32)
    img[:256] = 1.0
    return Panorama(img, hdr=False, name="two-colour")


def _pano(seed: int, w: int = 512) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((w // 2, w, 3), np.float32)
    img[: w // 4] = rng.uniform(0.5, 4.0, 3)  # HDR sky
    img[w // 4 :] = rng.uniform(0.05, 0.5, 3)  # ground
    img += rng.uniform(0, 0.2, img.shape).astype(np.float32)
    return img


@pytest.fixture(scope="module")
def pano_folder(tmp_path_factory):
    from photocal.imageio import write_image

    folder = tmp_path_factory.mktemp("panos")
    records = []
    for i in range(6):
        name = f"synth-{i}.exr"
        write_image(folder / name, _pano(i, 512 if i % 2 else 1024))
        records.append(
            {
                "file": name,
                "scene": f"synth-{i}",
                "source": "test",
                "version": "0",
                "licence": "CC0-1.0",
                "width": 0,
                "height": 0,
                "sha256": "",
                "original": name,
            }
        )
    (folder / "manifest.json").write_text(json.dumps({"panoramas": records}))
    return folder


@pytest.fixture(scope="session")
def download_cache(tmp_path_factory):
    """One folder of registry downloads for the whole run ($PHOTOCAL_DOWNLOAD_CACHE if set), so
    that the tests that fetch panoramas and meshes download each package once."""
    import os

    given = os.environ.get("PHOTOCAL_DOWNLOAD_CACHE")
    return Path(given) if given else tmp_path_factory.mktemp("downloads")
