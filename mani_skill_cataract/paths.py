"""Where the generated assets live (in a checkout and in an installed wheel alike), and the cache."""

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Callable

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


def cache_key(**fields) -> str:
    """A short stable digest of JSON-serialisable fields, naming a cache entry."""
    return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:16]


def cached_folder(out: Path, fill: Callable[[Path], None]) -> Path:
    """``out``, filled by ``fill(folder)`` the first time. The folder is filled aside and renamed into place, so
    one that exists is complete (a run that fails or races another leaves no half-written entry)."""
    if out.is_dir():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}-", dir=out.parent))
    try:
        fill(tmp)
        os.replace(tmp, out)
    except OSError:
        if not out.is_dir():  # not just another process caching the same entry first
            raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out
