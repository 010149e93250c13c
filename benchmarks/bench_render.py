"""Benchmark of the animation of the default run (BTD-PFP, seed 0). Prints a markdown report.

Run: ``python benchmarks/bench_render.py`` (``--repeats N``; ``--no-baseline`` skips the slow
reference). Measured in one process on the same recorded run, as medians over the repeats of
the wall time and of this process's CPU time (an MP4's ffmpeg runs in a child process whose
CPU time is not counted):

* ``animate(run, "run.gif")`` — artists created once, the static part drawn once and the
  moving part blitted, one shared palette for all frames;
* ``animate(run, "run.mp4")`` — the same frames piped to ffmpeg (when available);
* a baseline without the fast paths: every frame drawn from scratch on a cleared axes
  (``draw_state``, one full ``canvas.draw()`` per frame) and quantised to its own palette by
  Pillow. (The renderer before blitting was slower still — one patch per uncertainty circle,
  ``FuncAnimation`` with ``PillowWriter``: 36.4 s against 2.7 s measured in one process,
  see the README.)
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from PIL import Image

from btd_qp.sim import default_scenario, make_planner, render, simulate


def full_redraw_gif(run, path: Path, stride: int = 2, fps: int = 10, dpi: int = 80) -> None:
    """The straightforward renderer: a full redraw per frame, a palette per frame."""
    figsize, rect = render._animation_layout(run, dpi)
    fig = Figure(figsize=figsize, dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes(rect)
    images = []
    for k in render._animation_frames(run, stride):
        ax.clear()
        render.draw_state(ax, run, k)
        render._room_limits(ax, run)
        ax.set_title(render._frame_title(run, k), fontsize=9)
        canvas.draw()
        rgb = np.asarray(canvas.buffer_rgba())[..., :3]
        images.append(Image.fromarray(rgb).quantize(colors=256))
    images[0].save(path, save_all=True, append_images=images[1:], duration=1000 // fps, loop=0)


def timed(fn) -> tuple[float, float]:
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - wall, time.process_time() - cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--no-baseline", action="store_true")
    args = parser.parse_args()
    run = simulate(default_scenario(), make_planner("btd-pfp"), seed=0)
    frames = len(render._animation_frames(run, 2))
    load_before = os.getloadavg()
    cases = {"animate → GIF": "gif"}
    if render.ffmpeg_available():
        cases["animate → MP4"] = "mp4"
    results: dict[str, list[tuple[float, float]]] = {name: [] for name in cases}
    baseline: list[tuple[float, float]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeats):
            for name, suffix in cases.items():
                out = Path(tmp) / f"run.{suffix}"
                results[name].append(timed(lambda o=out: render.animate(run, o, progress=False)))
        if not args.no_baseline:
            baseline.append(timed(lambda: full_redraw_gif(run, Path(tmp) / "baseline.gif")))
    load_after = os.getloadavg()
    print(f"Default run, {frames} frames; load average {load_before[0]:.1f} → {load_after[0]:.1f}")
    print()
    print("| renderer | wall [s], median | CPU [s], median | repeats |")
    print("|---|---:|---:|---:|")
    rows = dict(results)
    if baseline:
        rows["full redraw per frame (baseline)"] = baseline
    for name, samples in rows.items():
        wall = statistics.median(s[0] for s in samples)
        cpu = statistics.median(s[1] for s in samples)
        print(f"| {name} | {wall:.2f} | {cpu:.2f} | {len(samples)} |")
    if baseline:
        gif_cpu = statistics.median(s[1] for s in results["animate → GIF"])
        print(f"\nGIF speed-up over the baseline (CPU): {baseline[0][1] / gif_cpu:.1f}×")


if __name__ == "__main__":
    main()
