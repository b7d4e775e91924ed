"""Shared fixtures: paths of the repository and of ../shared, small synthetic images."""

from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
REAL_CT_DIR = SHARED / "data" / "pelvic-fracture-ct"


def require_shared(path: Path = REAL_CT_DIR) -> Path:
    """Skip the calling test, with the reason, when ../shared (or a path in it) is absent."""
    if not path.exists():
        pytest.skip(f"{path} is absent: real-data tests need ../shared beside the project root")
    return path


@pytest.fixture
def oblique_image():
    """A small float CT-like image with anisotropic spacing, an offset origin and an oblique direction."""
    from scipy.spatial.transform import Rotation
    array = np.random.default_rng(1).normal(0, 50, size=(12, 14, 16)).astype(np.float32)
    image = sitk.GetImageFromArray(array)
    image.SetSpacing((0.8, 1.1, 2.5))
    image.SetOrigin((-40.0, 12.5, 300.0))
    image.SetDirection(Rotation.from_rotvec([0.2, -0.4, 0.3]).as_matrix().ravel().tolist())
    return image
