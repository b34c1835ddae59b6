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
    return write_pano_folder(tmp_path_factory.mktemp("panos"), 6)


@pytest.fixture(scope="module")
def twelve_panos(tmp_path_factory):
    """Enough scenes that a short training run learns more than the training scenes."""
    return write_pano_folder(tmp_path_factory.mktemp("panos12"), 12)


def write_pano_folder(folder: Path, count: int) -> Path:
    """``count`` synthetic HDR panoramas (sky above ground) and their manifest in ``folder``."""
    from photocal.imageio import write_image

    records = []
    for i in range(count):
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


@pytest.fixture(scope="session")
def free_port():
    """A function giving an unused TCP port on the loopback."""
    import socket

    def pick() -> int:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    return pick


@pytest.fixture
def chromium():
    """A headless Debian Chromium driven by Selenium (-> a factory taking the window size);
    CI must have it (its .ci/run installs it), elsewhere the test is skipped without it."""
    import os
    import shutil

    binary = shutil.which("chromium") or shutil.which("chromium-browser")
    driver_path = shutil.which("chromedriver")
    if not (binary and driver_path):
        if os.environ.get("CI") == "true":
            pytest.fail("CI must install chromium and chromium-driver (see .ci/run)")
        pytest.skip(
            "chromium / chromedriver not installed (apt-get install chromium chromium-driver)"
        )
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    browsers = []

    def start(width: int = 1280, height: int = 900):
        opts = webdriver.ChromeOptions()
        opts.binary_location = binary
        for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"):
            opts.add_argument(arg)
        if width < 500:  # below a desktop window's minimum: a phone's viewport, emulated
            metrics = {"width": width, "height": height, "pixelRatio": 3.0}
            opts.add_experimental_option("mobileEmulation", {"deviceMetrics": metrics})
        else:
            opts.add_argument(f"--window-size={width},{height}")
        browser = webdriver.Chrome(service=Service(driver_path), options=opts)
        browsers.append(browser)
        return browser

    yield start
    for b in browsers:
        b.quit()
