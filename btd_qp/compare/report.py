"""Outputs of the solver comparison: CSV of every measurement, medians, markdown, plots.

Files written by :func:`write_report` into the output folder:

``measurements.csv``
    Every measurement, one row per problem × method × settings × start × timing repeat
    (:data:`COLUMNS`; units in the column names).
``summary.csv``
    Medians over the timing repeats, one row per problem × method × settings × start.
``summary.md``
    Machine, command, grid, ground truths, warm-start meanings, and tables.
``results.json``
    Configuration, machine, notes, problems and the summary rows.
``time_vs_k_*.png``, ``time_vs_k_warm_*.png``, ``accuracy_vs_time_*.png``
    Log-log plots, one of each per settings preset (``*`` is ``default`` or ``high``): cold
    setup + solve and warm re-solve against ``k``; deviation against time.
"""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .families import FAMILIES

__all__ = [
    "COLUMNS",
    "SUMMARY_COLUMNS",
    "ComparisonResult",
    "markdown_summary",
    "plot_accuracy_vs_time",
    "plot_time_vs_k",
    "read_result",
    "summarise",
    "write_csv",
    "write_report",
]


@dataclass
class ComparisonResult:
    """Everything a comparison measured.

    Attributes
    ----------
    rows : list of dict
        Every measurement: one row per problem, method, settings, start (cold/warm) and
        timing repeat (see :data:`btd_qp.compare.report.COLUMNS`).
    problems : list of dict
        One per problem: family, k, seed, sizes, ground truth method, bounds chosen.
    notes : list of str
        Families skipped, problems that could not be generated, other remarks.
    config : dict
        The grid and options of the run.
    machine : dict
        Where it ran.
    elapsed_s : float
        Wall-clock duration of the run [s].
    """

    rows: list[dict[str, Any]]
    problems: list[dict[str, Any]]
    notes: list[str]
    config: dict[str, Any]
    machine: dict[str, Any]
    elapsed_s: float = 0.0

    def summary(self) -> list[dict[str, Any]]:
        """Medians over the repeats (see :func:`summarise`)."""
        return summarise(self.rows)


#: The integer columns that say which problem (after its family) and how large its program is.
_PROBLEM_COLUMNS = ("k", "seed", "degree", "n_targets", "n_vars", "n_eq", "n_ineq", "n_cones")
_TIME_COLUMNS = ("setup_time_s", "solve_time_s", "total_time_s", "assembly_time_s", "solver_time_s")
#: What the accuracy pass finds of one (problem, method, settings, start), in every repeat's
#: row; ``success`` is read from ``outcome``.
ACCURACY_COLUMNS: tuple[str, ...] = (
    "iterations",
    "outcome",
    "success",
    "status",
    "converged",
    "deviation_m",
    "deviation_rel",
    "tolerance_rel",
    "within_tolerance",
    "max_violation_rel",
    "feasibility_tol_rel",
    "feasible",
)
#: Columns of ``measurements.csv``, in order.
COLUMNS: tuple[str, ...] = (
    "family",
    *_PROBLEM_COLUMNS,
    *("method", "method_kind", "solver_class", "settings", "start", "repeat"),
    *_TIME_COLUMNS,
    *ACCURACY_COLUMNS,
    "reference_method",
    "note",
)
_KEY = ("family", "k", "seed", "method", "settings", "start")

#: Time columns whose spread over the timing repeats is summarised (min and max).
_SPREAD_COLUMNS = ("total_time_s", "solve_time_s")


def _summary_columns() -> tuple[str, ...]:
    out: list[str] = []
    for c in COLUMNS:
        out.append("repeats" if c == "repeat" else c)
        if c in _SPREAD_COLUMNS:
            stem = c[: -len("_s")]
            out += [f"{stem}_min_s", f"{stem}_max_s"]
    return tuple(out)


#: Columns of ``summary.csv``: the key, medians (and min, max) of the times over the
#: timing repeats, their number, accuracy.
SUMMARY_COLUMNS: tuple[str, ...] = _summary_columns()

FAMILY_ORDER = {name: i for i, name in enumerate(FAMILIES)}

# Outcomes whose point was accepted (the solver's answer passes the feasibility check).
_ACCEPTED = ("ok", "inaccurate")


def _median(values: Iterable[Any]) -> float | None:
    vals = [float(v) for v in values if v is not None and not _isnan(v)]
    return float(np.median(vals)) if vals else None


def _isnan(v: Any) -> bool:
    return isinstance(v, float) and math.isnan(v)


def summarise(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Median of every time column over the timing repeats of each key (and the min and
    max of the total and solve times: the repeats' spread).

    Parameters
    ----------
    rows : sequence of dict
        Rows of ``measurements.csv``.

    Returns
    -------
    list of dict
        One per (family, k, seed, method, settings, start), with ``repeats`` the number of
        timing repeats and the accuracy columns of the accuracy pass.
    """
    groups: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        groups[tuple(r.get(c) for c in _KEY)].append(r)
    out = []
    for rs in groups.values():
        first = dict(rs[0])
        first.pop("repeat", None)
        timed = [r for r in rs if r.get("repeat") is not None]
        for c in _TIME_COLUMNS:
            first[c] = _median(r.get(c) for r in timed)
        for c in _SPREAD_COLUMNS:
            vals = [float(r[c]) for r in timed if r.get(c) is not None and not _isnan(r[c])]
            stem = c[: -len("_s")]
            first[f"{stem}_min_s"] = min(vals) if vals else None
            first[f"{stem}_max_s"] = max(vals) if vals else None
        first["repeats"] = len(timed)
        out.append(first)
    return out


def _fmt(value: Any) -> str:
    if value is None or _isnan(value):
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def write_csv(
    rows: Sequence[dict[str, Any]], path: str | Path, columns: Sequence[str] = COLUMNS
) -> Path:
    """Write ``rows`` with ``columns`` (missing values empty) and return the path."""
    path = Path(path)
    with path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(columns)
        for r in rows:
            writer.writerow([_fmt(r.get(c)) for c in columns])
    return path


# --------------------------------------------------------------------------- markdown
def _ms(seconds: float | None) -> str:
    if seconds is None:
        return "—"
    ms = 1e3 * seconds
    if ms >= 100:
        return f"{ms:.0f}"
    if ms >= 10:
        return f"{ms:.1f}"
    if ms >= 1:
        return f"{ms:.2f}"
    return f"{ms:.3f}"


_SHORT = {
    "failed": "failed",
    "rejected": "rejected",
    "timeout": "timeout",
    "error": "error",
    "crashed": "error",
    "not applicable": "n/a",
    "skipped": "skip",
}


def _range(entries: list[dict[str, Any]], column: str) -> tuple[float, float] | None:
    """Spread of a cell: medians over seeds of the repeats' min and max (``None`` without
    at least two repeats)."""
    stem = column[: -len("_s")]
    accepted = [e for e in entries if e["outcome"] in _ACCEPTED and (e.get("repeats") or 0) >= 2]
    lo = _median(e.get(f"{stem}_min_s") for e in accepted)
    hi = _median(e.get(f"{stem}_max_s") for e in accepted)
    return None if lo is None or hi is None else (lo, hi)


def _cell(
    entries: list[dict[str, Any]],
    column: str = "total_time_s",
    best: tuple[float, float] | None = None,
) -> str:
    """Median over seeds of a time with the repeats' spread, or the outcome when no point
    was accepted.

    ``±p%``: half the min–max range of the repeats relative to the median; ``≈``: the
    range overlaps ``best`` (the fastest method's range), so the difference from the
    fastest is within the noise of the repeats.
    """
    if not entries:
        return ""
    accepted = [e for e in entries if e["outcome"] in _ACCEPTED]
    times = [e.get(column) for e in accepted if e.get(column) is not None]
    if not accepted:
        return _SHORT.get(entries[0]["outcome"], entries[0]["outcome"])
    median = _median(times)
    text = _ms(median)
    spread = _range(entries, column) if column in _SPREAD_COLUMNS else None
    if spread is not None and median:
        text += f" ±{50 * (spread[1] - spread[0]) / median:.0f}%"
        if best is not None and spread != best and spread[0] <= best[1]:
            text = "≈" + text
    if any(e["outcome"] == "inaccurate" for e in accepted):
        text += "‡"
    if len(accepted) < len(entries):
        text += "†"
    return text


def _fastest_range(
    groups: Iterable[list[dict[str, Any]]], column: str = "total_time_s"
) -> tuple[float, float] | None:
    """The spread of the fastest (lowest median) accepted cell among ``groups``."""
    best: tuple[float, tuple[float, float] | None] | None = None
    for entries in groups:
        accepted = [e for e in entries if e["outcome"] in _ACCEPTED]
        median = _median(e.get(column) for e in accepted)
        if median is not None and (best is None or median < best[0]):
            best = (median, _range(entries, column))
    return None if best is None else best[1]


def _index(summary: Sequence[dict[str, Any]]) -> dict[tuple, list[dict[str, Any]]]:
    idx: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for r in summary:
        idx[(r["family"], r["k"], r["method"], r["settings"], r["start"])].append(r)
    return idx


def _methods_in(summary: Sequence[dict[str, Any]], config: dict[str, Any]) -> list[str]:
    present = {r["method"] for r in summary}
    return [m for m in config.get("methods", sorted(present)) if m in present]


def _worst(values: Iterable[Any]) -> str:
    vals = [float(v) for v in values if v is not None and not _isnan(v)]
    return f"{max(vals):.1e}" if vals else "—"


def markdown_summary(result: ComparisonResult, command: str | None = None) -> str:
    """The ``summary.md`` text: context, the headline table and one table per family.

    Cells are median cold times (setup + solve) in ms, or the outcome when no answer was
    accepted (``failed``, ``rejected``, ``timeout``, ``error``, ``n/a``, ``skip``); ``‡`` marks
    an accepted answer outside the accuracy tolerance, ``†`` a failure on some seeds.
    """
    summary = result.summary()
    cfg = result.config
    mach = result.machine
    idx = _index(summary)
    methods = _methods_in(summary, cfg)
    fams = [f for f in cfg["families"] if any(r["family"] == f for r in summary)]
    ks = cfg["sizes"]
    lines = ["# BTD solver comparison", ""]
    lines.append(
        f"Machine: {mach.get('cpu')} ({mach.get('cores')} cores), Python {mach.get('python')}, "
        f"{mach.get('platform')}."
    )
    if command:
        lines.append(f"Command: `{command}` ({result.elapsed_s:.0f} s).")
    vers = ", ".join(f"{k} {v}" for k, v in mach.get("versions", {}).items())
    lines += [
        f"Versions: {vers}.",
        "",
        f"Grid: families {', '.join(cfg['families'])}; k = {', '.join(map(str, ks))}; "
        f"seeds {', '.join(map(str, cfg['seeds']))}; settings {', '.join(cfg['settings'])}; "
        f"{cfg['repeats']} timing repeat(s), medians reported. Accuracy pass on "
        f"{cfg['executor']}, per-problem time limit {cfg['timeout_s']} s; timing pass "
        "serial, one child process per combination.",
        "",
        "Ground truth: "
        + "; ".join(f"{f}: {ref}" for f, ref in cfg["reference"].items())
        + ". Deviation = max |ε − ε_ref| relative to max(1, max|ε_ref|) [m/m].",
        "",
        "Cells: median cold-start time, setup + solve, in **ms**, with `±p%` = half the "
        "min–max range of the timing repeats relative to the median; `≈` marks a method "
        "whose range overlaps that of the fastest method in the same column: that "
        "difference is within the repeats' noise, not a finding"
        + (
            " (with one repeat there is no spread: no difference in these tables is "
            "established; use --repeats 3 or more)"
            if cfg["repeats"] < 2
            else ""
        )
        + "; `‡` answer accepted but "
        "outside the solver class's tolerance (btd_qp.solve.TOLERANCES), `†` failed on some "
        "seeds; otherwise the outcome: `failed` (solver reports failure), `rejected` (claims "
        "success, violates the constraints), `timeout`, `error`, `n/a` (cannot take the "
        "problem), `skip` (skipped above a size, reason below).",
        "",
    ]
    # headline: largest size, both settings, every family
    kmax = max(ks)
    lines += [f"## Time to an answer at k = {kmax} [ms], cold start", ""]
    head = "| method | class |" + "".join(f" {f} ({s}) |" for s in cfg["settings"] for f in fams)
    lines += [head, "|---|---|" + "---:|" * (len(fams) * len(cfg["settings"]))]
    best = {
        (f, s): _fastest_range(idx.get((f, kmax, m, s, "cold"), []) for m in methods)
        for s in cfg["settings"]
        for f in fams
    }
    for m in methods:
        klass = next(r["solver_class"] for r in summary if r["method"] == m)
        cells = [
            _cell(idx.get((f, kmax, m, s, "cold"), []), best=best[(f, s)])
            for s in cfg["settings"]
            for f in fams
        ]
        lines.append(f"| {m} | {klass} | " + " | ".join(cells) + " |")
    lines.append("")
    for f in fams:
        prob = next((p for p in result.problems if p["family"] == f and p["k"] == kmax), None)
        lines += [f"## {f}: {FAMILIES[f].description}", ""]
        if prob:
            lines.append(
                f"At k = {kmax}: {prob['n_vars']} unknowns, {prob['n_eq']} equalities, "
                f"{prob['n_ineq']} inequalities, {prob['n_cones']} cones, "
                f"{prob['active_constraints']} inequality/cone constraints active at the "
                f"ground truth ({prob['reference_method']})."
            )
            lines.append("")
        for s in cfg["settings"]:
            lines += [
                f"settings = {s}: cold setup + solve [ms] per k; warm solve and iterations at "
                f"k = {kmax}; worst deviation over all k",
                "",
                "| method |"
                + "".join(f" k={k} |" for k in ks)
                + f" warm solve k={kmax} | iterations k={kmax} | worst deviation |",
                "|---|" + "---:|" * (len(ks) + 3),
            ]
            best_k = {
                k: _fastest_range(idx.get((f, k, m, s, "cold"), []) for m in methods) for k in ks
            }
            best_warm = _fastest_range(
                (idx.get((f, kmax, m, s, "warm"), []) for m in methods), "solve_time_s"
            )
            for m in methods:
                cells = [_cell(idx.get((f, k, m, s, "cold"), []), best=best_k[k]) for k in ks]
                warm = _cell(idx.get((f, kmax, m, s, "warm"), []), "solve_time_s", best_warm)
                its = [e.get("iterations") for e in idx.get((f, kmax, m, s, "cold"), [])]
                its_txt = ", ".join(str(i) for i in its if i is not None) or "—"
                dev = _worst(
                    e.get("deviation_rel")
                    for k in ks
                    for e in idx.get((f, k, m, s, "cold"), [])
                    if e["outcome"] in _ACCEPTED
                )
                lines.append(f"| {m} | " + " | ".join(cells) + f" | {warm} | {its_txt} | {dev} |")
            lines.append("")
    # reasons: cold start only; a skip once per family and settings (its first size)
    reasons: dict[str, list[tuple[tuple, str]]] = defaultdict(list)
    first_skip: set[tuple] = set()
    for r in sorted(summary, key=lambda r: (r["family"], r["settings"], r["k"])):
        if r["start"] != "cold" or r["outcome"] in (*_ACCEPTED, "not applicable"):
            continue
        if r["outcome"] == "skipped":
            combo = (r["method"], r["family"], r["settings"])
            if combo in first_skip:
                continue
            first_skip.add(combo)
            text = f"from k={r['k']}: {str(r['status'])[:200]}"
        else:
            text = f"k={r['k']}: **{r['outcome']}** (status: {str(r['status'])[:160]})"
        order = (FAMILY_ORDER.get(r["family"], 9), r["settings"], r["k"])
        reasons[r["method"]].append((order, f"{r['family']} ({r['settings']}) {text}"))
    if reasons or result.notes:
        lines += ["## Failures, skips and notes", ""]
        for n in result.notes:
            lines.append(f"- {n}")
        for m in methods:
            for _, why in sorted(reasons.get(m, ())):
                lines.append(f"- `{m}` — {why}")
        lines.append("")
    lines += ["## What warm start means", ""]
    for kind, text in cfg["warm_meaning"].items():
        lines.append(f"- **{kind}**: {text}")
    lines.append("")
    return "\n".join(lines)


# --------------------------------------------------------------------------- plots
# Colour = solver, line and marker = interface (cvxpy, qpsolvers, compiled), so the same
# solver through different interfaces is easy to compare.
_SOLVER_COLOURS = {
    "clarabel": "tab:blue",
    "daqp": "tab:orange",
    "ecos": "tab:green",
    "highs": "tab:purple",
    "osqp": "tab:brown",
    "piqp": "tab:pink",
    "proxqp": "tab:olive",
    "scs": "tab:cyan",
    "quadprog": "tab:gray",
}
_INTERFACE_STYLE = {
    "kkt": ("-", "o", 2.8),
    "operator": ("-", "s", 2.8),
    "cvxpy": ("--", "o", 1.2),
    "qpsolvers": (":", "^", 1.6),
    "compiled": ("-.", "s", 1.2),
    "compiled-direct": ("-.", "D", 1.6),
}


def _style(method: str) -> dict[str, Any]:
    """Matplotlib style of a method (see the colour/interface convention above)."""
    base = method.split("(", 1)[0]
    parts = base.split(":")
    if base == "kkt":
        colour, interface = "black", "kkt"
    elif base == "operator":
        colour, interface = "tab:red", "operator"
    else:
        solver = parts[-1].lower()
        colour = _SOLVER_COLOURS.get(solver, "tab:gray")
        interface = parts[0]
        if interface == "compiled" and len(parts) > 2 and parts[1] == "direct":
            interface = "compiled-direct"
    ls, marker, lw = _INTERFACE_STYLE.get(interface, ("-", "x", 1.2))
    variant = base != method  # a method with options: hollow markers
    return {
        "color": colour,
        "linestyle": ls,
        "linewidth": lw,
        "marker": marker,
        "markerfacecolor": "none" if variant else colour,
    }


def _grid(nfam: int) -> tuple[Any, Any]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ncol = 2 if nfam > 1 else 1
    nrow = math.ceil(nfam / ncol)
    fig, axes = plt.subplots(
        nrow, ncol, figsize=(4.9 * ncol + 2.5, 3.6 * nrow + 0.6), squeeze=False
    )
    return fig, axes


def _finish(
    fig: Any, axes: Any, nfam: int, methods: Sequence[str], title: str, path: str | Path
) -> Path:
    import matplotlib.pyplot as plt

    for ax in list(axes.flat)[nfam:]:
        ax.set_visible(False)
    handles: dict[str, Any] = {}
    for ax in axes.flat:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, h)
    names = [m for m in methods if m in handles]
    fig.legend(
        [handles[m] for m in names],
        names,
        loc="center right",
        fontsize=7.5,
        frameon=False,
        handlelength=3.2,
    )
    fig.suptitle(title, fontsize=11)
    width = fig.get_size_inches()[0]
    fig.tight_layout(rect=(0, 0, 1 - 2.4 / width, 0.95))
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    _shrink_png(path)
    return path


def _shrink_png(path: Path) -> None:
    """Re-save a plot with a 256-colour palette (a third of the size, same look)."""
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - pillow is a dependency, but optional here
        return
    with Image.open(path) as img:
        small = img.convert("RGB").quantize(colors=256)
    small.save(path, optimize=True)


def _families_in(result: ComparisonResult, summary: Sequence[dict[str, Any]]) -> list[str]:
    return [f for f in result.config["families"] if any(r["family"] == f for r in summary)]


def plot_time_vs_k(
    result: ComparisonResult,
    path: str | Path,
    settings: str = "default",
    start: str = "cold",
) -> Path:
    """Median time against ``k`` on log-log axes, one panel per family, one line per method.

    ``start="cold"`` draws setup + solve, ``"warm"`` the warm re-solve. Only accepted answers
    are drawn: a missing point is a failure, time-out, skip or ``n/a`` (see the summary).
    Returns the path written.
    """
    from matplotlib.ticker import FixedLocator, NullFormatter, NullLocator

    summary = [r for r in result.summary() if r["settings"] == settings and r["start"] == start]
    methods = _methods_in(summary, result.config)
    fams = _families_in(result, summary)
    fig, axes = _grid(len(fams))
    what = "setup + solve" if start == "cold" else "warm re-solve"
    sizes = result.config["sizes"]
    for ax, fam in zip(axes.flat, fams, strict=False):
        for m in methods:
            pts: dict[int, list[float]] = defaultdict(list)
            for r in summary:
                if r["family"] == fam and r["method"] == m and r["outcome"] in _ACCEPTED:
                    value = r["total_time_s"] if start == "cold" else r["solve_time_s"]
                    if value:
                        pts[r["k"]].append(1e3 * value)
            if not pts:
                continue
            ks = sorted(pts)
            ax.plot(ks, [np.median(pts[k]) for k in ks], label=m, markersize=3.5, **_style(m))
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.xaxis.set_major_locator(FixedLocator(sizes))
        ax.xaxis.set_minor_locator(NullLocator())
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xticklabels([str(k) for k in sizes])
        ax.set_title(f"{fam}: {FAMILIES[fam].description}", fontsize=8)
        ax.grid(True, which="major", alpha=0.35)
        ax.grid(True, which="minor", axis="y", alpha=0.12)
        ax.set_xlabel("number of segments k")
        ax.set_ylabel(f"{what} [ms]")
    return _finish(
        fig,
        axes,
        len(fams),
        methods,
        f"BTD: {what} time vs size (median of repeats, settings = {settings})",
        path,
    )


def plot_accuracy_vs_time(
    result: ComparisonResult, path: str | Path, settings: str = "default"
) -> Path:
    """Deviation from the ground truth against cold time, log-log, one panel per family.

    Every accepted answer at every size is a point (bigger marker: larger ``k``).
    Deviations below ``1e-16`` are drawn at ``1e-16``. Dashed lines: the tolerances of the
    solver classes (:data:`btd_qp.solve.TOLERANCES`). Returns the path written.
    """
    from ..solve import TOLERANCES

    summary = [
        r
        for r in result.summary()
        if r["settings"] == settings
        and r["start"] == "cold"
        and r["outcome"] in _ACCEPTED
        and r.get("total_time_s")
    ]
    methods = _methods_in(summary, result.config)
    fams = _families_in(result, summary)
    fig, axes = _grid(len(fams))
    floor = 1e-16
    tols = ", ".join(f"{t:.0e}" for t in sorted(set(TOLERANCES.values())))
    for ax, fam in zip(axes.flat, fams, strict=False):
        for m in methods:
            rs = sorted(
                (r for r in summary if r["method"] == m and r["family"] == fam),
                key=lambda r: r["k"],
            )
            if not rs:
                continue
            st = _style(m)
            ax.plot(
                [1e3 * r["total_time_s"] for r in rs],
                [max(float(r["deviation_rel"]), floor) for r in rs],
                color=st["color"],
                linestyle=st["linestyle"],
                linewidth=0.6,
                alpha=0.6,
            )
            ax.scatter(
                [1e3 * r["total_time_s"] for r in rs],
                [max(float(r["deviation_rel"]), floor) for r in rs],
                s=[6 + 5 * math.log2(r["k"]) for r in rs],
                marker=st["marker"],
                color=st["color"],
                label=m,
                alpha=0.85,
                edgecolors="none",
            )
        for tol in set(TOLERANCES.values()):
            ax.axhline(tol, color="grey", linestyle="--", linewidth=0.7)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_ylim(floor / 3, 10.0)
        ax.set_title(f"{fam}: {FAMILIES[fam].description}", fontsize=8)
        ax.grid(True, which="major", alpha=0.3)
        ax.set_xlabel("cold setup + solve [ms]")
        ax.set_ylabel("relative deviation [m/m]")
    return _finish(
        fig,
        axes,
        len(fams),
        methods,
        "BTD: deviation max|ε − ε_ref| / max(1, max|ε_ref|) vs time "
        f"(settings = {settings}; dashed: tolerances {tols})",
        path,
    )


# --------------------------------------------------------------------------- all outputs
def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return None if not math.isfinite(v) else v
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    return value


def result_json(result: ComparisonResult) -> dict[str, Any]:
    """The JSON document of ``results.json`` (NaN and infinity become ``null``)."""
    return _jsonable(
        {
            "command": result.config.get("command"),
            "config": result.config,
            "machine": result.machine,
            "elapsed_s": result.elapsed_s,
            "notes": result.notes,
            "problems": result.problems,
            "summary": [{c: r.get(c) for c in SUMMARY_COLUMNS} for r in result.summary()],
        }
    )


_INT_COLUMNS = (*_PROBLEM_COLUMNS, "repeat", "iterations")
_FLOAT_SUFFIXES = ("_s", "_m", "_rel")


def _parse_cell(column: str, text: str) -> Any:
    if text == "":
        return None
    if column in _INT_COLUMNS:
        return int(float(text))
    if text in ("true", "false"):
        return text == "true"
    if column.endswith(_FLOAT_SUFFIXES):
        return float(text)
    return text


def read_result(folder: str | Path) -> ComparisonResult:
    """Load a comparison written by :func:`write_report` (``measurements.csv`` +
    ``results.json``), e.g. to redraw the plots or rewrite the summary without re-running.
    """
    folder = Path(folder)
    doc = json.loads((folder / "results.json").read_text(encoding="utf-8"))
    with (folder / "measurements.csv").open(newline="", encoding="utf-8") as fh:
        rows = [{c: _parse_cell(c, v) for c, v in r.items()} for r in csv.DictReader(fh)]
    return ComparisonResult(
        rows=rows,
        problems=doc["problems"],
        notes=doc["notes"],
        config=doc["config"],
        machine=doc["machine"],
        elapsed_s=float(doc["elapsed_s"]),
    )


def write_report(
    result: ComparisonResult, out: str | Path, *, plots: bool = True, command: str | None = None
) -> dict[str, Path]:
    """Write every output of a comparison into the folder ``out`` (created if needed).

    Returns
    -------
    dict
        Output name → path.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if command:
        result.config["command"] = command
    command = result.config.get("command")
    paths = {
        "measurements": write_csv(result.rows, out / "measurements.csv"),
        "summary_csv": write_csv(result.summary(), out / "summary.csv", SUMMARY_COLUMNS),
    }
    md = out / "summary.md"
    md.write_text(markdown_summary(result, command), encoding="utf-8")
    paths["summary_md"] = md
    js = out / "results.json"
    js.write_text(json.dumps(result_json(result), indent=1), encoding="utf-8")
    paths["json"] = js
    if plots and result.rows:
        for s in result.config["settings"]:
            paths[f"time_vs_k_{s}"] = plot_time_vs_k(result, out / f"time_vs_k_{s}.png", s)
            paths[f"time_vs_k_warm_{s}"] = plot_time_vs_k(
                result, out / f"time_vs_k_warm_{s}.png", s, start="warm"
            )
            paths[f"accuracy_vs_time_{s}"] = plot_accuracy_vs_time(
                result, out / f"accuracy_vs_time_{s}.png", s
            )
    return paths
