"""The same plugin on every backend: linear plugins agree, conic ones are refused clearly."""

from __future__ import annotations

import numpy as np
import pytest

from btd_qp import available_methods, deform
from btd_qp.constraints import (
    AccelerationBound,
    CircleClearance,
    Corridor,
    CurvatureBound,
    LengthBound,
    SoftTargets,
    TargetTolerance,
    VelocityBound,
)
from btd_qp.exceptions import UnsupportedConstraintError

from .test_constraints_problems import CONIC, gentle_reference, inner_targets

# Agreement with the interior-point reference [m], per solver family (first-order solvers
# stop at a looser residual even with tight settings).
FIRST_ORDER = {"osqp", "scs"}
QP_METHODS = [
    m
    for m in available_methods()
    if m.startswith("qpsolvers:") or m in ("cvxpy:OSQP", "cvxpy:PIQP", "cvxpy:PROXQP")
]


def _linear_plugins():
    traj = gentle_reference()
    return [
        Corridor([[0.0, 1.0], [0.0, -1.0]], [0.9, 0.9]),
        VelocityBound(3.0, norm="inf"),
        CurvatureBound(1.5, linear=True),
        CircleClearance([[4.0, 1.4]], 0.3),
        SoftTargets(4.0),
    ], traj


@pytest.mark.parametrize("method", QP_METHODS)
def test_linear_plugins_agree_across_backends(method) -> None:
    plugins, traj = _linear_plugins()
    times, targets = inner_targets(traj)
    ref = deform(traj, times, targets, CONIC, constraints=plugins)
    res = deform(traj, times, targets, method, constraints=plugins)
    solver = method.split(":", 1)[1].lower()
    tol = 2e-3 if solver in FIRST_ORDER else 1e-5
    scale = max(1.0, np.abs(ref.displacements).max())
    assert np.abs(res.displacements - ref.displacements).max() <= tol * scale
    assert abs(res.cost - ref.cost) <= tol * max(1.0, ref.cost)
    # at least one plugin is active, so the agreement is not the trivial unconstrained one
    free = deform(traj, times, targets, CONIC, constraints=[SoftTargets(4.0)])
    assert ref.cost > free.cost + 1e-3


@pytest.mark.parametrize(
    "plugin",
    [
        VelocityBound(3.0),
        AccelerationBound(3.0),
        CurvatureBound(1.0),
        LengthBound(20.0),
        TargetTolerance(0.2),
    ],
    ids=lambda p: p.name,
)
@pytest.mark.parametrize("method", ["qpsolvers:osqp", "qpsolvers:quadprog", "cvxpy:OSQP"])
def test_conic_plugin_on_a_qp_backend_fails_clearly(plugin, method) -> None:
    if method not in available_methods():
        pytest.skip(f"{method} not installed")
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    assert plugin.kind == "conic"
    with pytest.raises(UnsupportedConstraintError) as info:
        deform(traj, times, targets, method, constraints=[plugin, SoftTargets(1.0)])
    assert plugin.name in str(info.value)


def test_conic_plugins_agree_across_conic_solvers() -> None:
    traj = gentle_reference()
    times, targets = inner_targets(traj)
    plugins = [VelocityBound(3.0), CurvatureBound(1.2), TargetTolerance(0.3)]
    ref = deform(traj, times, targets, CONIC, constraints=plugins)
    for method in ("cvxpy:ECOS", "cvxpy:SCS"):
        if method not in available_methods():
            continue
        res = deform(traj, times, targets, method, constraints=plugins)
        tol = 2e-3 if method.endswith("SCS") else 1e-5
        assert np.abs(res.displacements - ref.displacements).max() <= tol
