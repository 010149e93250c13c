"""Snapshot sheet and animation files."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from btd_qp.exceptions import ConfigurationError
from btd_qp.sim.loop import SimulationConfig, make_planner, simulate
from btd_qp.sim.render import animate, choose_instants, ffmpeg_available, snapshot_sheet
from btd_qp.sim.world import default_scenario


@pytest.fixture(scope="module")
def run():
    return simulate(
        default_scenario(), make_planner("btd-pfp"), config=SimulationConfig(time_limit=6.0)
    )


def test_snapshot_sheet_png(run, tmp_path):
    path = snapshot_sheet(run, tmp_path / "sheet.png", instants=[0, 30, 59], dpi=60)
    with Image.open(path) as im:
        assert im.format == "PNG"
        w, h = im.size
        assert h > w  # one row per instant, two columns
        pixels = np.asarray(im.convert("RGB"))
    # The obstacles' yellow (#f2c200) is drawn somewhere on the sheet.
    yellow = (
        (abs(pixels[..., 0] - 0xF2) < 12)
        & (abs(pixels[..., 1] - 0xC2) < 12)
        & (pixels[..., 2] < 40)
    )
    assert yellow.sum() > 100


def test_choose_instants_are_valid_cycles(run):
    ks = choose_instants(run, 4)
    assert 1 <= len(ks) <= 4 and ks == sorted(set(ks))
    assert all(0 <= k < len(run.plans) for k in ks)
    deformation = [p.deformation for p in run.plans]
    if max(deformation) > 0:
        assert int(np.argmax(deformation)) in ks


def test_gif_animation_has_one_frame_per_drawn_instant(run, tmp_path):
    path = animate(run, tmp_path / "run.gif", stride=15, dpi=40)
    with Image.open(path) as im:
        assert im.format == "GIF"
        # instants 0, 15, 30, 45 and the last one (60)
        assert im.n_frames == 5


def test_animation_rejects_bad_paths(run, tmp_path):
    with pytest.raises(ConfigurationError, match=r"\.gif or \.mp4"):
        animate(run, tmp_path / "run.avi")
    if not ffmpeg_available():
        with pytest.raises(ConfigurationError, match="ffmpeg"):
            animate(run, tmp_path / "run.mp4")


def test_unrecorded_runs_cannot_be_drawn(tmp_path):
    bare = simulate(
        default_scenario(),
        make_planner("pfp"),
        config=SimulationConfig(time_limit=1.0),
        record=False,
    )
    with pytest.raises(ConfigurationError, match="not recorded"):
        snapshot_sheet(bare, tmp_path / "x.png")
