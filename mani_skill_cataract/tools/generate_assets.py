"""Generate every committed asset: the eye's meshes (both stages) and textures, and the keratome.

    python -m mani_skill_cataract.tools.generate_assets [--out assets]

The output is deterministic; ``tests/test_assets.py`` regenerates it and compares it byte for byte with
the committed files. ``MANIFEST.json`` (written last) lists every file with its SHA-256.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

from PIL import Image

from mani_skill_cataract.agents.keratome.assets import write_keratome_assets
from mani_skill_cataract.anatomy.meshes import STAGES, build_meshes, texture_images, write_meshes
from mani_skill_cataract.anatomy.params import EyeParams
from mani_skill_cataract.paths import ASSET_DIR


def write_eye_assets(out_dir: Path, params: EyeParams | None = None) -> list[Path]:
    """Meshes of every part for both stages (``eye/<stage>/{tissue,render}/<part>.glb``) and the textures."""
    params = params or EyeParams()
    written = []
    for stage in STAGES:
        written += write_meshes(build_meshes(params, stage), out_dir / "eye" / stage)
    tex_dir = out_dir / "eye" / "textures"
    tex_dir.mkdir(parents=True, exist_ok=True)
    for name, img in sorted(texture_images().items()):
        path = tex_dir / name
        Image.fromarray(img, "RGBA").save(path, format="PNG", optimize=False, compress_level=9)
        written.append(path)
    return written


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def generate(out: Path) -> dict[str, str]:
    """Write all assets into ``out`` atomically: build in a temporary folder, then swap it in."""
    out = out.resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".assets-", dir=out.parent))
    try:
        files = write_eye_assets(tmp) + write_keratome_assets(tmp / "keratome")
        manifest = {str(p.relative_to(tmp)): sha256(p) for p in sorted(files)}
        (tmp / "__init__.py").write_text("")
        (tmp / "MANIFEST.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
        if out.exists():
            old = out.with_name(out.name + ".old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=ASSET_DIR, help=f"asset folder (default {ASSET_DIR})")
    args = parser.parse_args()
    manifest = generate(args.out)
    size = sum((args.out / k).stat().st_size for k in manifest)
    print(f"wrote {len(manifest)} files, {size / 1e6:.1f} MB, to {args.out}")


if __name__ == "__main__":
    main()
