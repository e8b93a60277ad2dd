"""The committed assets are exactly what the generator produces, and an installed wheel finds them."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

from mani_skill_cataract.paths import ASSET_DIR
from mani_skill_cataract.tools.generate_assets import generate, sha256

REPO = Path(__file__).resolve().parents[1]


def test_committed_assets_match_their_manifest():
    manifest = json.loads((ASSET_DIR / "MANIFEST.json").read_text())
    assert any(k.startswith("eye/high_poly/tissue/") for k in manifest)
    assert any(k.startswith("keratome/") and k.endswith(".urdf") for k in manifest)
    for rel, digest in manifest.items():
        assert sha256(ASSET_DIR / rel) == digest, rel


def test_regenerating_the_assets_reproduces_them_byte_for_byte(tmp_path):
    regenerated = generate(tmp_path / "assets")
    committed = json.loads((ASSET_DIR / "MANIFEST.json").read_text())
    assert regenerated == committed


def test_a_regular_wheel_install_finds_the_assets(tmp_path):
    wheel_dir, site, src = tmp_path / "wheel", tmp_path / "site", tmp_path / "src"
    # Build from a copy: setuptools writes build/ and *.egg-info next to the sources.
    shutil.copytree(
        REPO, src, ignore=shutil.ignore_patterns(".git", ".venv", "runs", "build", "*.egg-info", "__pycache__")
    )
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(wheel_dir),
            str(src),
        ],
        check=True,
    )
    (wheel,) = wheel_dir.glob("mani_skill_cataract-*.whl")
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site), str(wheel)], check=True
    )
    # Every package of the source tree must be in the wheel (setup.cfg lists them by hand).
    packages = sorted(
        ".".join(f.parent.relative_to(REPO).parts) for f in (REPO / "mani_skill_cataract").rglob("__init__.py")
    )
    probe = (
        "import importlib, json, mani_skill_cataract.paths as p;"
        # Each from the wheel, not from this checkout (an editable install would also serve a package left out).
        f"outside = [n for n in {packages!r} if not importlib.import_module(n).__file__.startswith({str(site)!r})];"
        "assert not outside, ('not in the wheel', outside);"
        "m = json.loads((p.ASSET_DIR / 'MANIFEST.json').read_text());"
        "missing = [k for k in m if not (p.ASSET_DIR / k).is_file()];"
        "print(p.ASSET_DIR); assert not missing, missing"
    )
    env = dict(os.environ, PYTHONPATH=str(site))
    out = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert Path(out.stdout.strip()).resolve() == (site / "mani_skill_cataract" / "assets").resolve()
