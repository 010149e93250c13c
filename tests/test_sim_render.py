"""Snapshot sheet and animation: files, content, and the fast renderer against a full redraw."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import EllipseCollection
from matplotlib.figure import Figure
from matplotlib.patches import Circle
from PIL import Image

from btd_qp.exceptions import ConfigurationError
from btd_qp.sim import render
from btd_qp.sim.loop import SimulationConfig, SimulationRun, make_planner, simulate
from btd_qp.sim.render import (
    animate,
    choose_instants,
    ffmpeg_available,
    instants_at,
    snapshot_sheet,
    snapshot_times,
)
from btd_qp.sim.world import default_scenario


@pytest.fixture(scope="module")
def run():
    return simulate(
        default_scenario(), make_planner("btd-pfp"), config=SimulationConfig(time_limit=6.0)
    )


@pytest.fixture(scope="module")
def khatib_run():
    return simulate(
        default_scenario(), make_planner("khatib"), config=SimulationConfig(time_limit=4.0)
    )


def _yellow(pixels: np.ndarray) -> np.ndarray:
    r, g, b = (pixels[..., i].astype(int) for i in range(3))
    return (abs(r - 0xF2) < 12) & (abs(g - 0xC2) < 12) & (b < 40)


def test_snapshot_sheet_png(run, tmp_path):
    path = snapshot_sheet(run, tmp_path / "sheet.png", instants=[0, 30, 59], dpi=60)
    with Image.open(path) as im:
        assert im.format == "PNG"
        w, h = im.size
        assert h > w  # one row per instant, two columns
        pixels = np.asarray(im.convert("RGB"))
    assert _yellow(pixels).sum() > 100  # the obstacles' yellow is drawn


def test_choose_instants_are_valid_cycles(run):
    ks = choose_instants(run, 4)
    assert 1 <= len(ks) <= 4 and ks == sorted(set(ks))
    assert all(0 <= k < len(run.plans) for k in ks)
    deformation = [p.deformation for p in run.plans]
    if max(deformation) > 0:
        assert int(np.argmax(deformation)) in ks


# ---------------------------------------------------------------------- the sheet's instants
def test_snapshot_times_are_even_and_end_at_the_end():
    t = snapshot_times(26.3, 4)
    np.testing.assert_allclose(t, [6.575, 13.15, 19.725, 26.3])
    np.testing.assert_allclose(np.diff(t), 26.3 / 4)
    with pytest.raises(ConfigurationError):
        snapshot_times(0.0)
    with pytest.raises(ConfigurationError):
        snapshot_times(10.0, 0)


def test_instants_at_maps_times_to_the_instant_at_or_before(run):
    dt = run.control_period
    ks = instants_at(run, [0.0, 1.0, 1.04, 2.0 - 1e-9, 1e3])
    assert ks[0] == 0
    assert run.times[ks[1]] == pytest.approx(1.0) and run.times[ks[2]] == pytest.approx(1.0)
    assert run.times[ks[3]] == pytest.approx(2.0 - dt) or run.times[ks[3]] == pytest.approx(2.0)
    assert ks[4] == len(run.times) - 1  # after the end: the last instant
    for k, t in zip(ks[:3], [0.0, 1.0, 1.04], strict=True):
        assert run.times[k] <= t + 1e-9 < run.times[k] + dt


def _row_titles(fig: Figure) -> list[str]:
    return [ax.get_title() for ax in fig.axes[::2]]


def test_default_sheet_spans_the_whole_run_and_shows_its_end(run):
    ks = instants_at(run, snapshot_times(run.duration, 4))
    assert ks[-1] == len(run.times) - 1
    fig = render._sheet_figure(run, ks, 4.0, 2.0)
    titles = _row_titles(fig)
    assert len(titles) == 4
    assert titles[-1].startswith(f"t = {run.duration:.1f} s") and "end of run" in titles[-1]


def test_sheets_of_different_planners_share_the_given_times(run, khatib_run):
    times = snapshot_times(max(run.duration, khatib_run.duration), 3)
    rows = []
    for r in (run, khatib_run):
        fig = render._sheet_figure(r, instants_at(r, times), 4.0, 2.0)
        rows.append([t.split("   ")[0] for t in _row_titles(fig)])
    # the shorter run shows its end in the rows after it; the others show the same times
    for a, b, t in zip(*rows, times, strict=True):
        if t <= min(run.duration, khatib_run.duration) + 1e-9:
            assert a == b == f"t = {t:.1f} s"


def _visible(ax: Axes) -> list:
    return [a for a in ax.get_children() if a.get_visible()]


def test_khatib_legend_lists_only_what_the_sheet_draws(khatib_run, run):
    fig = render._sheet_figure(khatib_run, [5, 20, 39], 4.0, 2.0)
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert not any("BTD" in label or "PFP" in label for label in labels)
    assert "predicted obstacle" not in labels  # Khatib takes obstacles as static
    assert "target points" not in labels  # nothing is deformed
    # the static obstacles get one uncertainty circle each, centred where Khatib takes
    # them to be (their current estimates)
    ax = fig.axes[0]
    k = 5
    n = khatib_run.scenario.n_obstacles
    (obstacle_circles,) = [
        c for c in _visible(ax) if isinstance(c, EllipseCollection) and len(c.get_offsets()) == n
    ]
    estimates = khatib_run.plans[k].predicted_obstacles[:, 0]
    np.testing.assert_allclose(obstacle_circles.get_offsets(), estimates)
    assert np.abs(estimates - khatib_run.obstacle_paths[k]).max() < 0.5
    # BTD-PFP's sheet has its targets and predictions, named after BTD
    labels = [t.get_text() for t in render._sheet_figure(run, [20], 4, 2).legends[0].get_texts()]
    assert "BTD target points" in labels and "predicted obstacle" in labels


def test_equal_aspect_panels_fill_their_boxes(run):
    """No wasted margins: each panel's drawn box is the box it was given."""
    fig = render._sheet_figure(run, [10, 50], 4.0, 2.0)
    FigureCanvasAgg(fig).draw()
    for ax in fig.axes:
        given = ax.get_position(original=True)
        drawn = ax.get_position(original=False)
        assert drawn.width == pytest.approx(given.width, rel=0.02)
        assert drawn.height == pytest.approx(given.height, rel=0.02)


# ---------------------------------------------------------------------- fast renderer
def _full_redraw(run: SimulationRun, k: int, drawn: set[str], k_sigma=2.0, dpi=80) -> np.ndarray:
    """Frame ``k`` drawn the straightforward way, independently of the scene code.

    A fresh figure of the animation's geometry and one full draw, with the artists made
    one by one as the original (pre-blitting) ``draw_state`` made them.
    """
    figsize, rect = render._animation_layout(run, dpi)
    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_axes(rect)
    render._room(ax, run)
    s = run.scenario
    sig = render._sigma
    reached = len([t for t in run.goal_times if t <= run.times[k] + 1e-9])
    for j, g in enumerate(s.goals):
        alpha = 0.45 if j < reached else 1.0
        ax.plot(*g, marker="*", ms=16, color=render.GOAL, mec="black", mew=0.6, alpha=alpha,
                zorder=6, ls="none")  # fmt: skip
        ax.annotate(f"goal {j + 1}", g, xytext=(6, 6), textcoords="offset points", fontsize=8,
                    color=render.GOAL, zorder=6)  # fmt: skip
    plan = run.plans[k] if k < len(run.plans) else None
    edge = render.OBSTACLE_EDGE
    for i in range(s.n_obstacles):
        c, r = run.obstacle_paths[k, i], float(s.obstacle_radii[i])
        ax.add_patch(Circle(c, r, fc=render.OBSTACLE, ec=edge, lw=1, zorder=4))
        if plan is not None:
            pred = plan.predicted_obstacles[i]
            ax.plot(pred[:, 0], pred[:, 1], ".-", color=edge, lw=0.7, ms=3, alpha=0.8, zorder=3)
            every = max(1, pred.shape[0] // 8)
            for j in range(0, pred.shape[0], every):
                rad = r + k_sigma * sig(plan.predicted_obstacle_cov[i, j])
                ax.add_patch(Circle(pred[j], rad, fill=False, ec=edge, lw=0.6, ls="--",
                                    alpha=max(0.15, 0.7 - 0.08 * j / every), zorder=3))  # fmt: skip
        else:
            rad = r + k_sigma * sig(run.obstacle_covariances[k, i, :2, :2])
            ax.add_patch(Circle(c, rad, fill=False, ec=edge, lw=0.6, ls="--", zorder=3))
    path = run.robot_path[: k + 1]
    ax.plot(path[:, 0], path[:, 1], "-", color=render.PATH, lw=1.2, alpha=0.6, zorder=5)
    p = run.robot_path[k]
    ax.add_patch(Circle(p, s.robot_radius, fc=render.ROBOT, ec="black", lw=0.6, zorder=7))
    rad = s.robot_radius + k_sigma * sig(run.robot_covariances[k, :2, :2])
    ax.add_patch(Circle(p, rad, fill=False, ec=render.ROBOT, lw=0.7, ls="--", zorder=7))
    if plan is not None:
        sp = plan.predicted_robot
        ax.plot(sp[:, 0], sp[:, 1], "o:", color=render.PREDICTION, ms=4, mfc="white", lw=1.0,
                zorder=8)  # fmt: skip
        moved = np.hypot(*(plan.targets - sp).T) > 1e-6
        if moved.any():
            ax.plot(plan.targets[moved, 0], plan.targets[moved, 1], "x", color=render.PLAN, ms=5,
                    zorder=8)  # fmt: skip
        tp = plan.trajectory_points
        ax.plot(tp[:, 0], tp[:, 1], "-", color=render.PLAN, lw=1.6, zorder=8)
        for j in range(1, sp.shape[0], max(1, sp.shape[0] // 8)):
            rad = k_sigma * sig(plan.predicted_robot_cov[j])
            ax.add_patch(Circle(sp[j], rad, fill=False, ec=render.PREDICTION, lw=0.5, ls=":",
                                alpha=0.5, zorder=2))  # fmt: skip
    render._room_limits(ax, run)
    ax.set_title(render._frame_title(run, k), fontsize=9)
    render._add_animation_legend(fig, run, drawn)
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


def _assert_same_picture(a: np.ndarray, b: np.ndarray, *, mean: float, frac: float) -> None:
    assert a.shape == b.shape
    diff = np.abs(a.astype(int) - b.astype(int)).max(axis=-1)
    assert diff.mean() < mean, diff.mean()
    assert (diff > 64).mean() < frac, (diff > 64).mean()


def test_blitted_frames_match_a_full_redraw(run):
    """Artists made once, updated and blitted over one background draw the same frames.

    Every frame of a stride-4 animation is produced (so stale state from earlier frames
    would show), and four of them are compared with an independent full redraw.
    """
    frames = render._animation_frames(run, 4)
    scene_drawn = render._Scene(
        Figure().add_subplot(), run, k_sigma=2.0
    )  # which kinds the run draws, for the legend of the reference
    for k in frames:
        scene_drawn.update(k)
    blitted = [f[..., :3] for f in render._blitted_frames(run, frames, 2.0, 80)]
    assert len(blitted) == len(frames)
    for idx in (0, 3, len(frames) // 2, len(frames) - 1):
        reference = _full_redraw(run, frames[idx], scene_drawn.drawn)
        # the same artists on the same pixels: only anti-aliasing noise may differ
        _assert_same_picture(blitted[idx], reference, mean=0.5, frac=0.002)
    # consecutive frames do differ (the world moves)
    assert np.abs(blitted[1].astype(int) - blitted[2].astype(int)).max() > 100


def _gif_colour_tables(data: bytes) -> list[bytes]:
    """The colour tables of a GIF file: the global one, then each image's (local or global)."""
    assert data[:6] in (b"GIF87a", b"GIF89a")
    flags = data[10]
    pos = 13
    glob = b""
    if flags & 0x80:
        size = 3 * 2 ** ((flags & 7) + 1)
        glob, pos = data[pos : pos + size], pos + size
    tables = [glob]

    def skip_sub_blocks(pos: int) -> int:
        while data[pos]:
            pos += data[pos] + 1
        return pos + 1

    while data[pos] != 0x3B:  # trailer
        if data[pos] == 0x21:  # extension: introducer, label, sub-blocks
            pos = skip_sub_blocks(pos + 2)
        elif data[pos] == 0x2C:  # image descriptor (10 bytes), [local table], LZW data
            packed = data[pos + 9]
            pos += 10
            if packed & 0x80:
                size = 3 * 2 ** ((packed & 7) + 1)
                tables.append(data[pos : pos + size])
                pos += size
            else:
                tables.append(glob)
            pos = skip_sub_blocks(pos + 1)
        else:
            raise AssertionError(f"unexpected GIF block {data[pos]:#x} at {pos}")
    return tables


def test_gif_frames_share_one_palette_and_keep_the_picture(run, tmp_path):
    path = animate(run, tmp_path / "run.gif", stride=15, dpi=40)
    frames = render._animation_frames(run, 15)
    rgb = [f[..., :3] for f in render._blitted_frames(run, frames, 2.0, 40)]
    tables = _gif_colour_tables(path.read_bytes())
    assert len(tables) == 1 + len(frames)
    assert len(tables[1]) == 768 and len(set(tables[1:])) == 1  # one palette for every frame
    with Image.open(path) as im:
        assert im.format == "GIF"
        assert im.n_frames == len(frames) == 5  # instants 0, 15, 30, 45 and the last (60)
        decoded = []
        for i in range(im.n_frames):
            im.seek(i)
            decoded.append(np.asarray(im.convert("RGB")))
    for a, b in zip(decoded, rgb, strict=True):
        _assert_same_picture(a, b, mean=3.0, frac=0.01)  # 256 shared colours


@pytest.mark.skipif(not ffmpeg_available(), reason="no ffmpeg (pip install imageio-ffmpeg)")
def test_mp4_has_every_frame(run, tmp_path):
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    path = animate(run, tmp_path / "run.mp4", stride=10, dpi=40)
    n_frames = len(render._animation_frames(run, 10))
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    decoded = [np.frombuffer(f, np.uint8) for f in reader]
    assert len(decoded) == n_frames
    w, h = meta["size"]
    first = decoded[0].reshape(h, w, 3)
    reference = next(render._blitted_frames(run, [0], 2.0, 40))[..., :3]
    assert first.shape == reference.shape
    # lossy H.264 in yuv420p: close on average
    assert np.abs(first.astype(int) - reference.astype(int)).mean() < 6


def test_animation_progress_bar(run, tmp_path, capsys):
    animate(run, tmp_path / "run.gif", stride=30, dpi=30, progress=True)
    assert "rendering run.gif" in capsys.readouterr().err
    animate(run, tmp_path / "quiet.gif", stride=30, dpi=30, progress=False)
    assert "rendering" not in capsys.readouterr().err


def test_animation_rejects_bad_paths(run, tmp_path):
    with pytest.raises(ConfigurationError, match=r"\.gif or \.mp4"):
        animate(run, tmp_path / "run.avi")
    with pytest.raises(ConfigurationError, match="stride"):
        animate(run, tmp_path / "run.gif", stride=0)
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


def test_a_failing_ffmpeg_is_reported_as_a_configuration_error(run, tmp_path):
    fake = tmp_path / "ffmpeg"
    fake.write_text("#!/bin/sh\necho 'Unknown encoder libx264' >&2\nexit 1\n")
    fake.chmod(0o755)
    frames = render._blitted_frames(run, [0, 1, 2], 2.0, 30)
    with pytest.raises(ConfigurationError, match="Unknown encoder"):
        render._write_mp4(frames, tmp_path / "x.mp4", 10, str(fake))
