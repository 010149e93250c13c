"""Fixed sparsity patterns: what lets a reusable handle take new numbers without a rebuild."""

from __future__ import annotations

import operator
from collections.abc import Sequence

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from ..qp import Block

__all__ = [
    "Pattern",
    "PatternGrew",
    "block_patterns",
    "block_values",
    "changed_matrices",
    "same_entries",
]


class PatternGrew(Exception):
    """A block has a non-zero outside its compiled pattern (the handle must be rebuilt)."""


class Pattern:
    """A fixed sparsity pattern; extracts a matrix's values in pattern (row-major) order."""

    __slots__ = ("_indices", "_indptr", "cols", "lin", "ncols", "rows", "shape")

    def __init__(self, matrix: sp.spmatrix) -> None:
        coo = sp.coo_matrix(matrix)
        coo.sum_duplicates()  # also sorts by (row, col)
        self.shape: tuple[int, int] = coo.shape
        self.ncols = coo.shape[1]
        self.rows = coo.row.astype(np.int64)
        self.cols = coo.col.astype(np.int64)
        self.lin = self.rows * self.ncols + self.cols
        csr = sp.csr_matrix((np.ones(self.lin.size), (self.rows, self.cols)), shape=self.shape)
        self._indptr = csr.indptr
        self._indices = csr.indices

    @property
    def nnz(self) -> int:
        return int(self.lin.size)

    def values(self, matrix: sp.spmatrix) -> NDArray[np.float64] | None:
        """Values of ``matrix`` at the pattern (``None`` if it has non-zeros outside it)."""
        if (
            sp.issparse(matrix)
            and matrix.format == "csr"
            and matrix.nnz == self.lin.size
            and np.array_equal(matrix.indptr, self._indptr)
            and np.array_equal(matrix.indices, self._indices)
        ):
            return np.array(matrix.data, dtype=np.float64)  # same pattern, same order
        coo = matrix.tocoo() if sp.issparse(matrix) else sp.coo_matrix(matrix)
        lin = coo.row.astype(np.int64) * self.ncols + coo.col
        pos = np.searchsorted(self.lin, lin)
        pos_c = np.minimum(pos, max(self.lin.size - 1, 0))
        inside = (pos < self.lin.size) & (self.lin[pos_c] == lin) if self.lin.size else lin < 0
        if not inside.all():
            if np.any(coo.data[~inside] != 0):
                return None
            pos_c, data = pos_c[inside], coo.data[inside]
        else:
            data = coo.data
        return np.bincount(pos_c, weights=data, minlength=self.lin.size)

    def union(self, matrix: sp.spmatrix) -> Pattern:
        """The pattern of both (for a rebuild after the pattern grew)."""
        ones = sp.coo_matrix((np.ones(self.nnz), (self.rows, self.cols)), shape=self.shape)
        both = (ones.tocsr() + abs(sp.coo_matrix(matrix)).tocsr()).tocoo()
        both.data[:] = 1.0
        return Pattern(both)

    def matrix(self, values: NDArray[np.float64]) -> sp.csr_matrix:
        """The sparse matrix with ``values`` on the pattern."""
        return sp.csr_matrix((values, (self.rows, self.cols)), shape=self.shape)


def block_patterns(
    blocks: Sequence[Block], previous: list[tuple[Pattern, ...]] | None = None
) -> list[tuple[Pattern, ...]]:
    """Patterns of every block's matrices (the union with ``previous`` where given)."""
    if previous is None:
        return [tuple(Pattern(m) for m in b.mats) for b in blocks]
    return [
        tuple(
            p if p.values(m) is not None else p.union(m) for p, m in zip(pats, b.mats, strict=True)
        )
        for pats, b in zip(previous, blocks, strict=True)
    ]


def changed_matrices(old: Sequence[object], new: Sequence[Block]) -> list[int]:
    """Indices of the blocks whose matrices are other objects than before (a block's
    vectors change every call; its matrices only when the plugin was re-evaluated)."""
    out = []
    for i, (o, b) in enumerate(zip(old, new, strict=True)):
        if o is b:
            continue
        if o is None:
            out.append(i)
            continue
        mats, last = b.mats, o.mats  # type: ignore[attr-defined]
        if len(mats) != len(last) or not all(map(operator.is_, mats, last)):
            out.append(i)
    return out


def same_entries(a: sp.spmatrix, b: sp.spmatrix) -> bool:
    """Whether two sparse matrices are the same object or store exactly the same entries
    (same format, shape and stored arrays: a plugin re-evaluated for a new reference returns
    new matrix objects, often with the same numbers)."""
    return bool(
        a is b
        or (
            a.format == b.format
            and a.shape == b.shape
            and a.nnz == b.nnz
            and np.array_equal(a.data, b.data)
            and np.array_equal(a.indices, b.indices)
            and np.array_equal(a.indptr, b.indptr)
        )
    )


def block_values(
    blocks: Sequence[Block], patterns: Sequence[tuple[Pattern, ...]]
) -> list[tuple[NDArray[np.float64], ...]]:
    """Every block's matrix values on its pattern; raises :class:`PatternGrew`."""
    out = []
    for b, pats in zip(blocks, patterns, strict=True):
        vals = []
        for p, m in zip(pats, b.mats, strict=True):
            v = p.values(m)
            if v is None:
                raise PatternGrew(b.source)
            vals.append(v)
        out.append(tuple(vals))
    return out
