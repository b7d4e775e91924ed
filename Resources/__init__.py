"""Data shipped with the package: reference anatomy, intensity model, icons, the module's .ui."""

from pathlib import Path

RESOURCES_DIR = Path(__file__).resolve().parent


def resource_path(name: str) -> Path:
    """Absolute path of a shipped resource file, e.g. ``resource_path("pelvis_reference.vtp")``."""
    path = RESOURCES_DIR / name
    if not path.exists():
        raise FileNotFoundError(f"{path}: shipped resource missing (broken installation?)")
    return path
