"""The BTD example pictures draw what their titles promise."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.patches import Circle
from PIL import Image

from btd_qp import PiecewiseBezier, deform
from btd_qp.examples import fig2_example, fig3_example
from btd_qp.exceptions import InvalidInputError
from btd_qp.plotting import plot_deformation


def test_fig3_example_carries_the_obstacle_its_field_comes_from() -> None:
    ex = fig3_example()
    ((centre, radius),) = ex.obstacles
    assert "obstacle" in ex.description
    start = ex.trajectory(ex.target_times)
    away = start - centre
    moved = np.linalg.norm(ex.vectors, axis=1) > 0
    # every non-zero vector points away from the obstacle, and the largest is nearest it
    assert (np.sum(ex.vectors[moved] * away[moved], axis=1) > 0).all()
    assert np.argmax(np.linalg.norm(ex.vectors, axis=1)) == np.argmin(np.linalg.norm(away, axis=1))
    # the deformed trajectory keeps farther from the disc than the original, densely sampled
    res = deform(ex.trajectory, ex.target_times, ex.targets)
    before = np.linalg.norm(ex.trajectory.sample(2000)[1] - centre, axis=1).min() - radius
    after = np.linalg.norm(res.trajectory.sample(2000)[1] - centre, axis=1).min() - radius
    assert 0 < before < after
    assert fig2_example().obstacles == ()


def test_plot_deformation_draws_the_obstacles_it_is_given() -> None:
    ex = fig3_example()
    res = deform(ex.trajectory, ex.target_times, ex.targets)
    fig, ax = plt.subplots()
    try:
        plot_deformation(
            ex.trajectory, res.trajectory, ex.target_times, ex.targets, ax=ax,
            obstacles=ex.obstacles,
        )  # fmt: skip
        discs = [p for p in ax.patches if isinstance(p, Circle)]
        assert len(discs) == 1
        np.testing.assert_allclose(discs[0].center, ex.obstacles[0][0])
        assert discs[0].radius == ex.obstacles[0][1]
        assert "obstacle" in [t.get_text() for t in ax.get_legend().get_texts()]
        # the whole disc is inside the view
        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        (cx, cy), r = discs[0].center, discs[0].radius
        assert x0 <= cx - r and cx + r <= x1 and y0 <= cy - r and cy + r <= y1
    finally:
        plt.close(fig)


def test_demo_plot_shows_the_obstacle(tmp_path: Path) -> None:
    from btd_qp.demo import _plot

    path = tmp_path / "examples.png"
    _plot([fig3_example(), fig2_example()], path)
    with Image.open(path) as im:
        pixels = np.asarray(im.convert("RGB")).astype(int)
    yellow = (
        (abs(pixels[..., 0] - 0xF2) < 12)
        & (abs(pixels[..., 1] - 0xC2) < 12)
        & (pixels[..., 2] < 40)
    )
    assert yellow.sum() > 2000  # a filled disc, not a legend swatch


def test_plot_deformation_refuses_a_3d_trajectory() -> None:
    line = PiecewiseBezier.line([0.0, 0.0, 0.0], [4.0, 1.0, 2.0], 0.0, 4.0, k=2)
    with pytest.raises(InvalidInputError, match="d = 3"):
        plot_deformation(line, line, [2.0], [[2.0, 1.0, 1.0]])
