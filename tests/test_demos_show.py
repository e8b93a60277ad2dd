"""``python -m mani_skill_cataract.demos show``: episodes rendered from a set's env states (the wound where the
incision summary says it is), the grid PNG and MP4, the wounds' polar plot, the table, and bad input.

One tiny set (2 episodes of ``left_2`` in low poly) is recorded once for the module; it is shown once with every
step's frame (the video) through the module's API and once without video through the command's function.
"""

from __future__ import annotations

import functools
import json
import math
import shutil

import h5py
import imageio.v2 as imageio
import matplotlib
import numpy as np
import pytest

from mani_skill_cataract.anatomy import EyeParams
from mani_skill_cataract.demos import record_set
from mani_skill_cataract.demos import show as show_module
from mani_skill_cataract.demos.__main__ import show as show_command
from mani_skill_cataract.demos.show import CAPTION_PX, GAP_PX, OUTPUTS, SCALE, changed, gather
from mani_skill_cataract.envs.cataract_scene import SENSOR_SIZE

SURGEON, STAGE, EPISODES = "left_2", "low_poly", 2
NAME = f"{SURGEON}-{STAGE}"
TILE_H, TILE_W = CAPTION_PX + SENSOR_SIZE * SCALE, SENSOR_SIZE * SCALE
GRID_SHAPE = (TILE_H, EPISODES * TILE_W + (EPISODES - 1) * GAP_PX, 3)


@pytest.fixture(scope="module")
def demo_set(tmp_path_factory):
    return record_set(SURGEON, STAGE, EPISODES, tmp_path_factory.mktemp("sets"), progress=False)


@pytest.fixture(scope="module")
def envs():
    """The image-making envs, made once for the module (each takes seconds)."""
    made: dict = {}
    yield made
    for env in made.values():
        env.close()


@pytest.fixture(scope="module")
def with_video(demo_set, envs, tmp_path_factory):
    out = tmp_path_factory.mktemp("shown") / "video"
    shown = gather([demo_set], episodes=4, every_step=True, envs=envs)  # more episodes asked than the set has
    return shown, shown.write(out, video=True), out


def _near(mask: np.ndarray, px: tuple[float, float], radius: float) -> np.ndarray:
    rows, cols = np.indices(mask.shape)
    return mask & (np.hypot(rows - px[0], cols - px[1]) <= radius)


def test_each_episode_is_rendered_from_its_states_with_the_wound_where_the_summary_puts_it(with_video):
    shown, _, _ = with_video
    assert [ep.entry["episode_id"] for ep in shown.episodes] == [0, 1]
    for ep in shown.episodes:
        assert len(ep.frames) == ep.entry["elapsed_steps"] + 1  # the reset state, then one per step
        assert ep.frames[0].shape == (SENSOR_SIZE, SENSOR_SIZE, 3) and ep.frames[0].dtype == np.uint8
        row, col = ep.wound_px
        assert 0 <= row < SENSOR_SIZE and 0 <= col < SENSOR_SIZE
        # The wound is on the left half (left_2, 150-210 deg): the image's left side, as the camera's +x is right.
        assert col < SENSOR_SIZE / 2 - 10
        # The last frame differs from the first at the wound (the blade lies over part of it, so both count) ...
        assert _near(changed(ep.frames[0], ep.frames[-1]), ep.wound_px, 8).sum() >= 40
        # ... and with the blade put back where it started, what remains of the change is the wound alone, painted
        # from the last tissue state: a patch of the opening's size (some 2.8 mm, ~15 px wide) at the projected centre.
        mask = ep.wound_mask
        assert mask.sum() >= 40
        assert _near(mask, ep.wound_px, 14).sum() >= 0.9 * mask.sum()
        rows, cols = np.nonzero(mask)
        assert math.hypot(rows.mean() - row, cols.mean() - col) < 8


def test_the_grid_png_and_the_video(with_video):
    shown, files, out = with_video
    assert set(files) == set(OUTPUTS) and all(p.is_file() for p in files.values())
    assert sorted(p.name for p in out.iterdir()) == sorted(OUTPUTS.values())  # no temporary file left over
    png = imageio.imread(files["grid"])
    assert png.shape == GRID_SHAPE
    for i, ep in enumerate(shown.episodes):
        x = i * (TILE_W + GAP_PX)
        tile = png[CAPTION_PX:, x : x + TILE_W]
        np.testing.assert_array_equal(tile[::SCALE, ::SCALE], ep.frames[-1])  # the last frame, enlarged
        assert (png[:CAPTION_PX, x : x + TILE_W] < 128).any()  # a caption is written
    steps = max(len(ep.frames) for ep in shown.episodes)
    reader = imageio.get_reader(files["video"], format="FFMPEG")
    try:
        video = [frame for frame in reader]
        assert reader.get_meta_data()["fps"] == 20
    finally:
        reader.close()
    assert len(video) == steps and video[0].shape == GRID_SHAPE
    # H.264 is lossy: frames match on average; where the first episode's view changed (the blade, the wound), the
    # video changed too, and much more than the codec's error.
    first = shown.episodes[0]
    tile0 = lambda frame: frame[CAPTION_PX:, :TILE_W][::SCALE, ::SCALE].astype(float)  # noqa: E731
    assert np.abs(tile0(video[0]) - first.frames[0]).mean() < 4
    assert np.abs(video[-1].astype(float) - png).mean() < 4
    moved = changed(first.frames[0], first.frames[-1])
    d = np.abs(tile0(video[0]) - tile0(video[-1])).max(-1)
    assert d[moved].mean() > 30 and d[~moved].mean() < 5


def test_the_wounds_polar_plot(with_video, demo_set):
    shown, files, _ = with_video
    meta = json.loads(demo_set.with_suffix(".json").read_text())
    limbus_mm = EyeParams().cornea_diameter_mm / 2
    ax = shown.figure.axes[0]
    points = np.concatenate([c.get_offsets() for c in ax.collections])
    expected = [
        (math.radians(ep["incision"]["wound_phi_deg"]), limbus_mm - ep["incision"]["entry_inside_limbus_mm"])
        for ep in meta["episodes"]
    ]
    np.testing.assert_allclose(sorted(map(tuple, points)), sorted(expected), rtol=1e-6)
    assert {t.get_text() for t in ax.texts} >= {"right_1", "right_2", "right_3", "left_1", "left_2", "left_3"}
    png = imageio.imread(files["wounds"])[..., :3].astype(float)
    assert png.shape[:2] == (730, 700)
    assert (png.min(-1) < 200).mean() > 0.02  # not blank: grids, boundaries, labels, points
    # Each wound's marker is drawn where its data coordinates put it, in the surgeon's colour over white.
    colour = 0.85 * np.array(matplotlib.colormaps["tab10"](0)[:3]) * 255 + 0.15 * 255
    for theta, r in expected:
        x, y = ax.transData.transform((theta, r))
        row, col = round(png.shape[0] - y), round(x)
        patch = png[row - 2 : row + 3, col - 2 : col + 3]
        assert (np.abs(patch - colour).max(-1) < 30).sum() >= 15


def test_the_command_without_video(demo_set, envs, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(show_module, "gather", functools.partial(show_module.gather, envs=envs))  # the module's env
    out = tmp_path / "out"
    show_command([demo_set], out, episodes=4, video=False)
    printed = capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == ["episodes.png", "table.md", "wounds.png"]
    assert imageio.imread(out / "episodes.png").shape == GRID_SHAPE
    lines = (out / "table.md").read_text().strip().splitlines()
    assert len(lines) == 3  # header, rule, one row per set
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    row = dict(zip(header, (c.strip() for c in lines[2].strip("|").split("|"))))
    assert row["set"] == NAME and row["surgeon"] == SURGEON and row["episodes"] == str(EPISODES)
    assert "\n".join(lines) in printed and "px of the top view changed by the wound" in printed


def test_a_failed_write_leaves_the_folder_as_it_was(with_video, tmp_path, monkeypatch):
    shown, _, _ = with_video
    out = tmp_path / "out"
    out.mkdir()
    (out / "table.md").write_text("an older table\n")

    def broken(path, frames):
        path.write_bytes(b"half a video")
        raise OSError("disk full")

    monkeypatch.setattr(show_module, "write_video", broken)
    with pytest.raises(OSError, match="disk full"):
        shown.write(out, video=True)
    assert [p.name for p in out.iterdir()] == ["table.md"]
    assert (out / "table.md").read_text() == "an older table\n"


def _copy_set(src, folder):
    folder.mkdir()
    for suffix in (".h5", ".json"):
        shutil.copy(src.with_suffix(suffix), folder / f"{NAME}{suffix}")
    return folder / f"{NAME}.h5"


def test_bad_input_names_the_file_and_writes_nothing(demo_set, tmp_path):
    truncated = _copy_set(demo_set, tmp_path / "truncated")
    data = truncated.read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    no_states = _copy_set(demo_set, tmp_path / "no_states")
    with h5py.File(no_states, "a") as f:
        del f["traj_1/env_states"]
    (tmp_path / "empty").mkdir()
    cases = [
        (truncated, "truncated or corrupt", str(truncated)),
        (no_states, "traj_1 has no env_states", str(no_states)),
        (tmp_path / "empty", "no set in it", str(tmp_path / "empty")),
        (tmp_path / "missing.h5", "no such file", str(tmp_path / "missing.json")),
    ]
    for path, problem, named in cases:
        out = tmp_path / f"out_{path.stem}"
        with pytest.raises(SystemExit) as e:
            # the good set first: a bad one later still stops the command before it writes anything
            show_command([demo_set, path], out, episodes=4, video=False)
        assert problem in str(e.value) and named in str(e.value), str(e.value)
        assert not out.exists() or not any(out.iterdir())
