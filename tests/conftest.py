from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
FR1 = REPO / "data" / "tum" / "fr1_desk9"
FR3 = REPO / "data" / "tum" / "fr3_cabinet6"


@pytest.fixture
def rng():
    return np.random.default_rng(0)
