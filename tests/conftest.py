import math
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


def deg(x):
    return math.radians(x)
