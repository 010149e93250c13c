"""The solver comparison: a tiny grid end to end, its outputs, failures, errors, the CLI.

No wall-clock asserts: times are checked for presence, units and sign only.
"""

from __future__ import annotations

import csv
import json
import pickle
import time

import numpy as np
import pytest

from btd_qp.cli import main
from btd_qp.compare import COLUMNS, families, report, sweep
from btd_qp.compare.families import FAMILIES, make_problem
from btd_qp.compare.sweep import (
    MethodSpec,
    comparison_methods,
    resolve_methods,
    run_comparison,
)
from btd_qp.exceptions import InvalidInputError, UnknownMethodError
from btd_qp.solve import TOLERANCES, solve_program

FAMS = [f for f in FAMILIES if families.family_available(f)[0]]
METHODS = [
    "kkt",
    "operator",
    "cvxpy:CLARABEL",
    "cvxpy:OSQP",
    "qpsolvers:clarabel",
    "qpsolvers:osqp",
    "cvxpy:OSQP(max_iter=1)",  # injected failure: an absurd iteration limit
]
if "compiled:direct:clarabel" in comparison_methods():
    METHODS.append("compiled:direct:clarabel")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """One tiny sweep (k = 4, every available family, both settings) and its outputs."""
    result = run_comparison(
        families=FAMS,
        sizes=[4],
        methods=METHODS,
        settings=("default", "high"),
        repeats=2,
        executor="serial",
        timeout_s=20.0,
        progress=False,
    )
    out = tmp_path_factory.mktemp("compare")
    paths = report.write_report(result, out, command="pytest")
    return result, paths


def _rows(path):
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def test_outputs_exist_with_columns_and_units(tiny):
    _result, paths = tiny
    for key in (
        "measurements",
        "summary_csv",
        "summary_md",
        "json",
        "time_vs_k_default",
        "accuracy_vs_time_high",
    ):
        assert paths[key].exists() and paths[key].stat().st_size > 0
    with open(paths["measurements"], newline="", encoding="utf-8") as fh:
        header = next(csv.reader(fh))
    assert tuple(header) == COLUMNS
    # units in the names of every measured quantity
    for col in (
        "setup_time_s",
        "solve_time_s",
        "total_time_s",
        "solver_time_s",
        "assembly_time_s",
        "deviation_m",
    ):
        assert col in header
    assert not [c for c in header if "time" in c and not c.endswith("_s")]
    rows = _rows(paths["measurements"])
    assert {r["family"] for r in rows} == set(FAMS)
    assert {r["settings"] for r in rows} == {"default", "high"}
    assert {r["start"] for r in rows} == {"cold", "warm"}
    assert {r["method"] for r in rows} == set(METHODS)
    md = paths["summary_md"].read_text(encoding="utf-8")
    assert "| method |" in md and "Ground truth" in md and "pytest" in md
    doc = json.loads(paths["json"].read_text(encoding="utf-8"))
    assert doc["config"]["methods"] == METHODS


def test_repeats_are_recorded_and_summarised_by_the_median(tiny):
    result, _paths = tiny
    rows = [
        r
        for r in result.rows
        if r["method"] == "kkt"
        and r["family"] == "square"
        and r["settings"] == "high"
        and r["start"] == "cold"
    ]
    assert sorted(r["repeat"] for r in rows) == [0, 1]
    for r in rows:
        assert r["setup_time_s"] > 0 and r["solve_time_s"] > 0
        assert r["total_time_s"] == pytest.approx(r["setup_time_s"] + r["solve_time_s"])
    summary = [
        s
        for s in result.summary()
        if s["method"] == "kkt"
        and s["family"] == "square"
        and s["settings"] == "high"
        and s["start"] == "cold"
    ]
    assert len(summary) == 1 and summary[0]["repeats"] == 2
    assert summary[0]["solve_time_s"] == pytest.approx(
        float(np.median([r["solve_time_s"] for r in rows]))
    )


def test_converged_solvers_agree_with_the_ground_truth_at_high_settings(tiny):
    result, _ = tiny
    checked = 0
    for r in result.rows:
        if r["settings"] != "high" or "(" in r["method"] or not r.get("converged"):
            continue
        tol = TOLERANCES[r["solver_class"]]
        assert r["tolerance_rel"] == tol
        assert r["deviation_rel"] <= tol, (r["method"], r["family"], r["deviation_rel"])
        assert r["feasible"] and r["outcome"] == "ok"
        checked += 1
    assert checked > 20
    # the closed form and the operator are the ground truth of equality families
    for r in result.rows:
        if r["method"] in ("kkt", "operator") and FAMILIES[r["family"]].equality_only:
            assert r["outcome"] == "ok" and r["deviation_rel"] <= TOLERANCES["closed-form"]


def test_inapplicable_methods_are_recorded_not_run(tiny):
    result, _ = tiny
    for r in result.rows:
        if r["method"] in ("kkt", "operator") and not FAMILIES[r["family"]].equality_only:
            assert r["outcome"] == "not applicable" and r["success"] is False
        if r["family"] == "conic" and r["method"] in ("cvxpy:OSQP", "qpsolvers:clarabel"):
            assert r["outcome"] == "not applicable"


def test_injected_failure_is_recorded_and_the_sweep_goes_on(tiny):
    result, _ = tiny
    bad = [r for r in result.rows if r["method"] == "cvxpy:OSQP(max_iter=1)"]
    assert bad
    for r in bad:
        if r["outcome"] == "not applicable":
            continue
        assert r["success"] is False and r["outcome"] in ("failed", "rejected")
        assert r["status"]
    # the same solver without the absurd option succeeded on the same problems
    good = [
        r
        for r in result.rows
        if r["method"] == "cvxpy:OSQP"
        and r["settings"] == "high"
        and r["outcome"] != "not applicable"
    ]
    assert good and all(r["success"] for r in good)


def test_linear_family_bounds_bind_and_stay_feasible(tiny):
    result, _ = tiny
    if "linear" not in FAMS:
        pytest.skip("constraints.VelocityBound/Corridor not available")
    spec = make_problem("linear", 8, seed=3)
    program = spec.program()
    viol = program.violations(np.zeros(program.n_vars))  # ε = 0 is feasible
    assert viol["VelocityBound"] == 0.0 and viol["Corridor"] == 0.0 and viol["btd"] < 1e-12
    for p in result.problems:
        if not FAMILIES[p["family"]].equality_only:
            assert p["active_constraints"] > 0, p  # the bounds bind at the ground truth
    assert set(spec.info) == {"VelocityBound.v_max [m/s]", "Corridor half-width [m]"}
    for v in spec.info.values():
        assert v["reference_needs"] < v["value"] < v["free_solution_needs"]


def test_problems_are_seeded():
    a, b, c = (
        make_problem("freedom", 8, 1),
        make_problem("freedom", 8, 1),
        make_problem("freedom", 8, 2),
    )
    np.testing.assert_array_equal(a.targets, b.targets)
    assert not np.array_equal(a.targets, c.targets)


def test_crash_and_timeout_are_recorded(monkeypatch):
    real = sweep.RUNNERS["qpsolvers"]

    def patched(spec, method, settings):
        if method.solver == "osqp":
            raise RuntimeError("injected crash")
        if method.solver == "piqp":
            time.sleep(30.0)
        return real(spec, method, settings)

    monkeypatch.setitem(sweep.RUNNERS, "qpsolvers", patched)
    result = run_comparison(
        families=["square"],
        sizes=[4, 8],
        methods=["kkt", "qpsolvers:osqp", "qpsolvers:piqp", "qpsolvers:clarabel"],
        settings="high",
        repeats=1,
        executor="serial",
        timeout_s=0.5,
        progress=False,
    )
    by = {(r["method"], r["k"]): r for r in result.rows if r["start"] == "cold"}
    assert by[("qpsolvers:osqp", 4)]["outcome"] == "error"
    assert "injected crash" in by[("qpsolvers:osqp", 4)]["status"]
    assert by[("qpsolvers:piqp", 4)]["outcome"] == "timeout"
    assert by[("qpsolvers:piqp", 8)]["outcome"] == "skipped"
    assert "timed out at k=4" in by[("qpsolvers:piqp", 8)]["status"]
    for k in (4, 8):  # the others were measured
        assert by[("qpsolvers:clarabel", k)]["outcome"] == "ok"
        assert by[("kkt", k)]["solve_time_s"] > 0


def test_unknown_names_raise_listing_the_valid_ones():
    with pytest.raises(InvalidInputError, match="valid families: square"):
        run_comparison(families=["nope"], progress=False)
    with pytest.raises(UnknownMethodError, match="valid methods here: kkt, operator"):
        resolve_methods(["cvxpy:NOT_A_SOLVER"])
    with pytest.raises(UnknownMethodError, match="matches nothing"):
        resolve_methods("gurobi:*")
    with pytest.raises(UnknownMethodError, match="valid settings"):
        run_comparison(families=["square"], settings="extreme", progress=False)
    with pytest.raises(UnknownMethodError, match="key=value"):
        resolve_methods(["cvxpy:OSQP(1, 2)"])
    with pytest.raises(InvalidInputError, match="sizes"):
        run_comparison(families=["square"], sizes=[2], progress=False)


def test_method_patterns_and_variants():
    cvx = [m.name for m in resolve_methods("cvxpy:*")]
    assert cvx and all(m.startswith("cvxpy:") for m in cvx)
    specs = resolve_methods("kkt, qpsolvers:osqp(eps_abs=1e-6, polish=True)")
    assert specs[1] == MethodSpec(
        "qpsolvers:osqp(eps_abs=1e-6, polish=True)",
        "qpsolvers:osqp",
        {"eps_abs": 1e-6, "polish": True},
    )
    assert specs[1].solver_class == "first-order" and specs[0].solver_class == "closed-form"


def test_tasks_pickle_for_the_process_pool_and_dask():
    spec = make_problem("square", 4, 0)
    item = sweep._CheckItem(spec, MethodSpec("kkt", "kkt"), "high", np.zeros(24), 5.0)
    back = pickle.loads(pickle.dumps(item))
    np.testing.assert_array_equal(back.spec.targets, spec.targets)
    assert sweep._check_task(back)[0]["outcome"] in ("ok", "inaccurate")


def test_the_sweep_times_the_library_handle():
    """No model of its own: the comparison's cold solve is deform's solve, to the bit."""
    spec = make_problem("linear" if "linear" in FAMS else "freedom", 6, 0)
    method = resolve_methods("cvxpy:CLARABEL")[0]
    cold, _ = sweep._run(spec, method, "high")
    ref = solve_program(spec.program(), "cvxpy:CLARABEL", diagnose=False)
    np.testing.assert_array_equal(cold.x, ref.displacements.ravel())


def test_cli_json_on_stdout(tmp_path, capsys):
    code = main(
        [
            "compare",
            "--families",
            "square",
            "--sizes",
            "4",
            "--methods",
            "kkt,qpsolvers:piqp",
            "--settings",
            "high",
            "--repeats",
            "1",
            "--executor",
            "serial",
            "--out",
            str(tmp_path),
            "--json",
            "--no-plots",
            "--no-progress",
        ]
    )
    assert code == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["outputs"]["measurements"].endswith("measurements.csv")
    assert {r["method"] for r in doc["summary"]} == {"kkt", "qpsolvers:piqp"}
    assert (tmp_path / "summary.md").exists()


def test_cli_rejects_unknown_family(tmp_path, capsys):
    assert main(["compare", "--families", "bogus", "--out", str(tmp_path)]) == 2
    assert "valid families" in capsys.readouterr().err


def test_written_results_read_back_and_replot(tiny, tmp_path):
    result, paths = tiny
    back = report.read_result(paths["measurements"].parent)
    assert len(back.rows) == len(result.rows)
    assert back.config["command"] == "pytest"
    a = {(r["family"], r["method"], r["settings"], r["start"]): r for r in result.summary()}
    b = {(r["family"], r["method"], r["settings"], r["start"]): r for r in back.summary()}
    assert a.keys() == b.keys()
    for key, r in a.items():
        assert b[key]["outcome"] == r["outcome"]
        if r["solve_time_s"] is not None:
            assert b[key]["solve_time_s"] == pytest.approx(r["solve_time_s"])
    again = report.write_report(back, tmp_path, plots=False)
    assert again["summary_md"].read_text(encoding="utf-8").startswith("# BTD solver comparison")
