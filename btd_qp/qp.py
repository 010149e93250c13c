"""Assembly of a BTD problem and its plugins into one convex program.

Standard form on ``x = ε.ravel()`` (C order):

    minimise    ½ xᵀ P x + qᵀ x + r
    subject to  A x = b,   G x ≤ h,   ||F_i x + g_i||₂ ≤ c_i·x + e_i

with ``P = 2c (M_tot ⊗ I_d)`` and the layout's equality rows scaled as in
:class:`~btd_qp.kkt.KKTSystem` (cost × ``c = 1/mean(h)``, rows × ``1/max|A_i|``), so that
every solver sees a problem whose conditioning does not depend on the time unit
(docs/design.md, fact 5). This is the only place where the scaling is written out.

The program is kept as *blocks* — the BTD rows, then each plugin's equalities,
inequalities, cones and cost terms — so that the compiled path can rebuild it cheaply with
new numbers on fixed sparsity patterns, and the answer check can scale every block by its
own magnitude. The stacked matrices ``P, A, G`` are built on demand.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Literal

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from ._validation import frozen
from .exceptions import InvalidInputError
from .plugin import Constraint, ConstraintTerms, FormulationContext, SecondOrderCones
from .problem import DeformationLayout, DeformationProblem, effective_weights

__all__ = [
    "Block",
    "ConvexProgram",
    "btd_part",
    "build_program",
    "effective_weights",
    "plugin_blocks",
]

BlockKind = Literal["eq", "ineq", "soc", "cost"]


@dataclass(frozen=True, eq=False)
class Block:
    """One block of a :class:`ConvexProgram`.

    Attributes
    ----------
    kind : {"eq", "ineq", "soc", "cost"}
        ``M x = v``, ``M x ≤ v`` (``mats = (M,)``, ``vecs = (v,)``); cones
        ``||F x + g|| ≤ c x + e`` (``mats = (F, c)``, ``vecs = (g, e)``, ``dim = q``); or the
        cost term ``||F' x − g'||²`` of the scaled objective (``mats = (F',)``,
        ``vecs = (g',)``, ``F' = √(c w) F``).
    source : str
        ``"btd"`` or the plugin's name.
    """

    kind: BlockKind
    source: str
    mats: tuple[sp.csr_matrix, ...]
    vecs: tuple[NDArray[np.float64], ...]
    dim: int = 0
    name: str = ""

    @property
    def rows(self) -> int:
        """Rows (``eq``/``ineq``/``cost``) or number of cones (``soc``)."""
        return int(self.vecs[1].shape[0]) if self.kind == "soc" else int(self.vecs[0].shape[0])

    @cached_property
    def row_norms(self) -> NDArray[np.float64]:
        """``‖row‖₁`` per row, or per cone ``‖F_i‖₁ + ‖c_i‖₁`` (the check's scale)."""
        norms = np.asarray(abs(self.mats[0]).sum(axis=1)).ravel()
        if self.kind != "soc":
            return norms
        per_cone = norms.reshape(self.rows, self.dim).sum(axis=1)
        return per_cone + np.asarray(abs(self.mats[1]).sum(axis=1)).ravel()

    def signature(self) -> tuple:
        """Kind and shapes (what must not change between compiled re-solves)."""
        return (
            self.kind,
            self.dim,
            tuple(m.shape for m in self.mats),
            tuple(v.shape for v in self.vecs),
        )


class ConvexProgram:
    """A BTD problem in standard conic-QP form (see module docstring).

    Parameters
    ----------
    problem : DeformationProblem
    P0 : sparse, shape (n, n)
        The scaled BTD cost ``2c (M ⊗ I_d)`` (with the soft-target penalty).
    q0 : ndarray, shape (n,)
    r0 : float
    blocks : list of Block
        ``blocks[0]`` is the BTD equality block, then the plugins' blocks.
    plugin_names : list of str

    ``ConvexProgram(problem)`` alone is the plain BTD program, assembled only when a matrix
    is asked for (the closed form solves it without: docs/design.md, fact 4).
    """

    def __init__(
        self,
        problem: DeformationProblem,
        P0: sp.csc_matrix | None = None,
        q0: NDArray[np.float64] | None = None,
        r0: float = 0.0,
        blocks: list[Block] | None = None,
        plugin_names: Sequence[str] = (),
    ) -> None:
        self.problem = problem
        self.plugin_names = list(plugin_names)
        #: True for the plain BTD program (no plugin blocks).
        self.plain = blocks is None or len(blocks) == 1
        if P0 is not None and q0 is not None and blocks is not None:
            self.__dict__.update(P0=P0, q0=q0, r0=float(r0), blocks=blocks)

    @cached_property
    def _parts(self) -> tuple[sp.csc_matrix, NDArray[np.float64], float, list[Block]]:
        P0, q0, r0, head = btd_part(self.problem)
        return P0, q0, r0, [head]

    @cached_property
    def P0(self) -> sp.csc_matrix:
        """The scaled BTD cost matrix."""
        return self._parts[0]

    @cached_property
    def q0(self) -> NDArray[np.float64]:
        """The scaled BTD linear cost."""
        return self._parts[1]

    @cached_property
    def r0(self) -> float:
        """The scaled BTD constant cost."""
        return self._parts[2]

    @cached_property
    def blocks(self) -> list[Block]:
        """The BTD equality block, then the plugins' blocks."""
        return self._parts[3]

    def _of(self, *kinds: str) -> list[Block]:
        if self.plain and "eq" not in kinds:
            return []
        return [b for b in self.blocks if b.kind in kinds]

    @property
    def n_vars(self) -> int:
        """Number of scalar unknowns."""
        return int(self.problem.n_vars)

    @property
    def n_btd_rows(self) -> int:
        """Rows of ``A`` that come from the BTD layout itself (the first ones)."""
        return self.problem.layout.n_rows * self.problem.dim

    @cached_property
    def P(self) -> sp.csc_matrix:
        """``P0 + Σ 2 F'ᵀF'`` over the cost blocks."""
        costs = self._of("cost")
        if not costs:
            return self.P0
        P = self.P0
        for b in costs:
            P = P + 2.0 * (b.mats[0].T @ b.mats[0])
        return sp.csc_matrix(P)

    @cached_property
    def q(self) -> NDArray[np.float64]:
        """Linear cost ``q0 − Σ 2 F'ᵀ g'``."""
        q = self.q0.copy()
        for b in self._of("cost"):
            q -= 2.0 * (b.mats[0].T @ b.vecs[0])
        return q

    @cached_property
    def r(self) -> float:
        """Constant of the objective."""
        return self.r0 + sum(float(b.vecs[0] @ b.vecs[0]) for b in self._of("cost"))

    @cached_property
    def A(self) -> sp.csr_matrix:
        """Every equality row, BTD first."""
        return sp.vstack([b.mats[0] for b in self._of("eq")], format="csr")

    @cached_property
    def b(self) -> NDArray[np.float64]:
        """Right-hand side of ``A x = b``."""
        return np.concatenate([b.vecs[0] for b in self._of("eq")])

    @cached_property
    def G(self) -> sp.csr_matrix:
        """Every inequality row (``(0, n)`` without any)."""
        ineq = self._of("ineq")
        if not ineq:
            return sp.csr_matrix((0, self.n_vars))
        return sp.vstack([b.mats[0] for b in ineq], format="csr")

    @cached_property
    def h(self) -> NDArray[np.float64]:
        """Right-hand side of ``G x ≤ h``."""
        ineq = self._of("ineq")
        return np.concatenate([b.vecs[0] for b in ineq]) if ineq else np.zeros(0)

    @cached_property
    def cones(self) -> list[SecondOrderCones]:
        """The cone batches, in block order."""
        return [
            SecondOrderCones(b.mats[0], b.vecs[0], b.mats[1], b.vecs[1], b.dim, b.name)
            for b in self._of("soc")
        ]

    @cached_property
    def groups(self) -> list[tuple[str, str, int, int]]:
        """``(kind, source, start, stop)``: rows of ``A``, ``G`` or cone batch indices."""
        out: list[tuple[str, str, int, int]] = []
        at = {"eq": 0, "ineq": 0, "soc": 0}
        for b in self.blocks:
            if b.kind == "cost":
                continue
            size = 1 if b.kind == "soc" else b.rows
            out.append((b.kind, b.source, at[b.kind], at[b.kind] + size))
            at[b.kind] += size
        return out

    @property
    def is_linear(self) -> bool:
        """True when there are no cones (any QP solver applies)."""
        return not self._of("soc")

    @property
    def has_inequalities(self) -> bool:
        """True when there are inequality rows or cones."""
        return bool(self._of("ineq", "soc"))

    def sources(self, *kinds: str) -> list[str]:
        """Sorted names of the sources with blocks of ``kinds``."""
        return sorted({b.source for b in self._of(*kinds)})

    def objective(self, x: NDArray[np.float64]) -> float:
        """Value of the scaled objective at ``x``."""
        value = 0.5 * float(x @ (self.P0 @ x)) + float(self.q0 @ x) + self.r0
        for b in self._of("cost"):
            res = b.mats[0] @ x - b.vecs[0]
            value += float(res @ res)
        return value

    def block_residuals(self, x: NDArray[np.float64]) -> list[NDArray[np.float64]]:
        """Per constraint block: signed residual per row (``eq``: ``Mx − v``; ``ineq``:
        ``max(Mx − v, 0)``; ``soc``: ``max(‖Fx + g‖ − (cx + e), 0)`` per cone)."""
        out = []
        for b in self.blocks:
            if b.kind == "cost":
                out.append(np.zeros(0))
            elif b.kind == "eq":
                out.append(b.mats[0] @ x - b.vecs[0])
            elif b.kind == "ineq":
                out.append(np.maximum(b.mats[0] @ x - b.vecs[0], 0.0))
            else:
                lhs = np.linalg.norm((b.mats[0] @ x + b.vecs[0]).reshape(b.rows, b.dim), axis=1)
                out.append(np.maximum(lhs - (b.mats[1] @ x + b.vecs[1]), 0.0))
        return out

    def violations(self, x: NDArray[np.float64]) -> dict[str, float]:
        """Largest violation of each source's constraints at ``x`` (scaled units, ≥ 0)."""
        out: dict[str, float] = {}
        for b, res in zip(self.blocks, self.block_residuals(x), strict=True):
            if b.kind == "cost":
                continue
            out[b.source] = max(out.get(b.source, 0.0), float(np.abs(res).max(initial=0.0)))
        return out

    def max_violation(self, x: NDArray[np.float64]) -> float:
        """Largest violation over all constraints at ``x``."""
        return max(self.violations(x).values(), default=0.0)

    def with_blocks(
        self, q0: NDArray[np.float64], r0: float, b0: NDArray[np.float64], plugins: list[Block]
    ) -> ConvexProgram:
        """The same layout with new BTD data and plugin blocks (for the compiled path)."""
        btd = self.blocks[0]
        head = Block("eq", "btd", btd.mats, (b0,), name="btd")
        return ConvexProgram(self.problem, self.P0, q0, r0, [head, *plugins], self.plugin_names)


def btd_part(
    problem: DeformationProblem,
) -> tuple[sp.csc_matrix, NDArray[np.float64], float, Block]:
    """``(P0, q0, r0, BTD equality block)`` of ``problem``, scaled (module docstring)."""
    lay = problem.layout
    d = problem.dim
    c = lay.cost_scale
    eye_d = sp.identity(d, format="csr")
    P0 = sp.csc_matrix((2.0 * c) * sp.kron(lay.cost_matrix, eye_d, format="csc"))
    q0 = -c * problem.cost_linear().ravel()
    r0 = 0.0
    if lay.soft_index.size:
        w = lay.target_weights[lay.soft_index]
        r0 = c * float(np.sum(w * np.sum(problem.vectors[lay.soft_index] ** 2, axis=1)))
    A0 = scaled_btd_rows(lay, d)
    b0 = (lay.row_scale[:, None] * problem.equality_rhs()).ravel()
    return P0, q0, r0, Block("eq", "btd", (A0,), (b0,), name="btd")


def scaled_btd_rows(layout: DeformationLayout, dim: int) -> sp.csr_matrix:
    """``(R A) ⊗ I_d``: the layout's equality rows, each scaled by ``1/max|A_i|``."""
    return sp.kron(
        sp.diags(layout.row_scale) @ layout.A, sp.identity(dim, format="csr"), format="csr"
    )


def _block(
    kind: BlockKind,
    source: str,
    mats: tuple[Any, ...],
    vecs: tuple[NDArray[np.float64], ...],
    dim: int = 0,
    name: str = "",
) -> Block:
    """``Block(kind, source, mats, vecs, dim, name)`` without the frozen dataclass's
    ``__init__`` (one ``object.__setattr__`` per field): the same fields, for the blocks of
    the compiled re-solve's every call (tests/test_update_terms.py)."""
    block = object.__new__(Block)
    block.__dict__.update(kind=kind, source=source, mats=mats, vecs=vecs, dim=dim, name=name)
    return block


def _finite_vector(value: object, rows: int, plugin: str, what: str) -> NDArray[np.float64]:
    if (
        type(value) is np.ndarray
        and value.dtype == np.float64
        and value.shape == (rows,)
        and np.isfinite(value).all()
    ):  # a float vector of the right length (the built-ins'): what the checks below return
        return value
    try:
        vec = np.asarray(value, dtype=np.float64).ravel()
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"plugin {plugin} returned a non-numeric {what}") from exc
    if vec.shape != (rows,):
        raise InvalidInputError(
            f"plugin {plugin} returned {what} of shape {vec.shape}; expected ({rows},)"
        )
    if not np.isfinite(vec).all():
        raise InvalidInputError(f"plugin {plugin} returned NaN or infinity in {what}")
    return vec


def _checked_matrix(value: object, n: int, plugin: str, what: str) -> sp.csr_matrix:
    if np.iscomplexobj(value) or (sp.issparse(value) and np.iscomplexobj(value.data)):
        raise InvalidInputError(f"plugin {plugin} returned a complex {what}")
    try:
        mat = sp.csr_matrix(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"plugin {plugin} returned a non-numeric {what}") from exc
    if mat.ndim != 2 or mat.shape[1] != n:
        raise InvalidInputError(
            f"plugin {plugin} returned {what} of shape {mat.shape}; expected (r, {n})"
        )
    if not np.isfinite(mat.data).all():
        raise InvalidInputError(f"plugin {plugin} returned NaN or infinity in {what}")
    return mat


def _same_pattern(value: object, last: sp.csr_matrix) -> sp.csr_matrix | None:
    """``value`` itself if it is a float CSR matrix with exactly the shape and sparsity
    pattern of ``last`` (a matrix :func:`_checked_matrix` validated: scipy's constructor
    checked its index arrays), else ``None``. Its values are still to be checked. Index
    arrays shared read-only with ``last`` are its pattern (``CurvatureBound``'s)."""
    if type(value) is not sp.csr_matrix or value.shape != last.shape:
        return None
    data, ptr, ind = value.data, value.indptr, value.indices
    if (
        data.dtype != np.float64
        or data.shape != last.data.shape
        or ptr.shape != last.indptr.shape
        or ind.shape != last.indices.shape
        or ptr.dtype.kind != "i"
        or ind.dtype.kind != "i"
        or not _same_index(ptr, last.indptr)
        or not _same_index(ind, last.indices)
    ):
        return None
    return value


def _same_index(a: NDArray[Any], b: NDArray[Any]) -> bool:
    """Whether two index arrays are equal: at once when they are one frozen array (read-only
    down its base chain: a read-only view of a writable array can change under it)."""
    return (a is b and frozen(a)) or np.array_equal(a, b)


def plugin_blocks(
    plugin: Constraint,
    terms: ConstraintTerms | None,
    n: int,
    cost_scale: float,
    known: dict[object, Any] | None = None,
) -> list[Block]:
    """Validate one plugin's terms and normalise them into blocks.

    Every matrix must have ``n`` columns and finite entries, every right-hand side the
    matching length, every cost weight be finite and ``≥ 0`` (so that the objective stays
    convex: ``w ||F x − g||²`` is positive semidefinite exactly when ``w ≥ 0``).

    ``known`` (the compiled path): the plugin's matrix objects validated last time, keyed by
    ``id``, each with its validated form. A matrix that *is* one of them is taken as it was
    (not converted or checked again); a new float CSR matrix with exactly the shape and
    sparsity pattern of the validated matrix in the same place last time has only its values
    checked (finite); on return ``known`` holds this call's matrices only.

    Raises
    ------
    InvalidInputError
        Naming the plugin and what is wrong.
    """
    name = plugin.name
    if terms is None:
        return []
    if not isinstance(terms, ConstraintTerms):
        raise InvalidInputError(
            f"plugin {name}.terms() must return ConstraintTerms or None, got {type(terms).__name__}"
        )
    if plugin.kind == "linear" and terms.cones:
        raise InvalidInputError(
            f"plugin {name} declares kind='linear' but returned second-order cones; "
            "declare kind='conic'"
        )
    seen = dict(known) if known is not None else {}
    if known is not None:
        known.clear()
    slot = 0

    def _finite_matrix(value: object, n: int, plugin: str, what: str) -> sp.csr_matrix:
        nonlocal slot
        hit = seen.get(id(value))
        if hit is not None and hit[0] is value:
            mat = hit[1]
        else:
            last = seen.get(("slot", slot))
            mat = _same_pattern(value, last) if last is not None else None
            if mat is None:
                mat = _checked_matrix(value, n, plugin, what)
            elif not np.isfinite(mat.data).all():
                raise InvalidInputError(f"plugin {plugin} returned NaN or infinity in {what}")
        if known is not None:
            known[id(value)] = (value, mat)
            known[("slot", slot)] = mat
        slot += 1
        return mat

    out: list[Block] = []
    for kind, items in (("eq", terms.equalities), ("ineq", terms.inequalities)):
        for rows in items:
            label = f"rows {rows.name!r}" if rows.name else "rows"
            mat = _finite_matrix(rows.matrix, n, name, label)
            rhs = _finite_vector(rows.rhs, mat.shape[0], name, f"the right-hand side of {label}")
            out.append(_block(kind, name, (mat,), (rhs,), name=rows.name))  # type: ignore[arg-type]
    for cone in terms.cones:
        label = f"cones {cone.name!r}" if cone.name else "cones"
        q = int(cone.dim)
        F = _finite_matrix(cone.F, n, name, f"F of {label}")
        c = _finite_matrix(cone.c, n, name, f"c of {label}")
        count = c.shape[0]
        if q < 1 or F.shape[0] != count * q:
            raise InvalidInputError(
                f"plugin {name} returned {label} with F of {F.shape[0]} rows for {count} cones "
                f"of dimension {q}; expected {count} × {q}"
            )
        g = _finite_vector(cone.g, F.shape[0], name, f"g of {label}")
        e = _finite_vector(cone.e, count, name, f"e of {label}")
        out.append(_block("soc", name, (F, c), (g, e), dim=q, name=cone.name))
    for cost in terms.costs:
        label = f"cost {cost.name!r}" if cost.name else "cost"
        w = float(cost.weight)
        if not np.isfinite(w) or w < 0:
            raise InvalidInputError(
                f"plugin {name} returned {label} with weight {w:g}; a weight must be finite "
                "and ≥ 0 (a negative weight makes the problem non-convex)"
            )
        F = _finite_matrix(cost.F, n, name, f"F of {label}")
        g = _finite_vector(cost.g, F.shape[0], name, f"g of {label}")
        s = float(np.sqrt(cost_scale * w))
        out.append(_block("cost", name, (s * F,), (s * g,), name=cost.name))
    return out


def check_constraints(constraints: Sequence[object]) -> list[Constraint]:
    """The plugins as a list, each checked to be a :class:`Constraint`."""
    out = list(constraints)
    for c in out:
        if not isinstance(c, Constraint):
            raise InvalidInputError(
                "constraints must be instances of btd_qp.plugin.Constraint (e.g. "
                f"btd_qp.constraints.CurvatureBound(0.5)), got {type(c).__name__}"
            )
    return out


def build_program(
    problem: DeformationProblem,
    constraints: Sequence[Constraint] = (),
    context: FormulationContext | None = None,
) -> ConvexProgram:
    """Assemble ``problem`` and the plugins' terms into a :class:`ConvexProgram`.

    Parameters
    ----------
    problem : DeformationProblem
        Its layout must already carry the plugins' target weights (``deform`` does this).
    constraints : sequence of Constraint
    context : FormulationContext, optional
        The context handed to the plugins (default: a new one for ``problem``).
    """
    cons = check_constraints(constraints)
    if not cons:
        return ConvexProgram(problem)  # assembled only if a backend asks for the matrices
    P0, q0, r0, head = btd_part(problem)
    ctx = context if context is not None else FormulationContext(problem)
    blocks = [head]
    c = problem.layout.cost_scale
    for plugin in cons:
        blocks += plugin_blocks(plugin, plugin.terms(ctx), problem.n_vars, c)
    return ConvexProgram(problem, P0, q0, r0, blocks, [p.name for p in cons])
