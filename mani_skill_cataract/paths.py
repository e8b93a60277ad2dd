"""Where the generated assets live (in a checkout and in an installed wheel alike), and the cache."""
import os
from pathlib import Path

_PACKAGE_DIR = Path(__file__).resolve().parent


def _find_asset_dir() -> Path:
    # A wheel carries assets/ inside the package; a checkout (editable or not) has it beside the package.
    for candidate in (_PACKAGE_DIR / "assets", _PACKAGE_DIR.parent / "assets"):
        if (candidate / "MANIFEST.json").is_file():
            return candidate
    # Before the generator has run (it writes MANIFEST.json last) the checkout's folder is the target.
    return _PACKAGE_DIR.parent / "assets"


ASSET_DIR: Path = _find_asset_dir()
EYE_ASSET_DIR: Path = ASSET_DIR / "eye"
KERATOME_ASSET_DIR: Path = ASSET_DIR / "keratome"


def cache_dir() -> Path:
    """Generated data that is not shipped (meshes of other eyes, voxel grids): ``$MANI_SKILL_CATARACT_CACHE``
    or ``~/.cache/mani_skill_cataract``."""
    return Path(os.environ.get("MANI_SKILL_CATARACT_CACHE", Path.home() / ".cache" / "mani_skill_cataract"))
