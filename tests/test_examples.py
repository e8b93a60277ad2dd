"""The README's main command: the reference surgeon's complete incision rendered in both stages."""

from __future__ import annotations

import numpy as np
from PIL import Image

from mani_skill_cataract.examples.render_episode import SENSORS, Args, main


def test_the_demo_renders_a_complete_incision_with_the_wound_in_view(tmp_path, capsys):
    main(Args(out=tmp_path, video=False))
    printed = capsys.readouterr().out
    for stage in ("low_poly", "high_poly"):
        assert f"[{stage}] success" in printed and "wound in right_2" in printed
        for cam in SENSORS:
            start, end = (np.asarray(Image.open(tmp_path / stage / f"{cam}_{tag}.png")) for tag in ("start", "end"))
            assert start.shape == end.shape == (128, 128, 3) and not np.array_equal(start, end)
        assert (tmp_path / stage / "human_end.png").exists()
