"""Static polygons and line strings (walls) as the discs the planners understand.

The planners of :mod:`btd_qp.pfp` know obstacles only as discs (an
:class:`~btd_qp.pfp.ObjectEstimate`: state, covariance, radius). A static IR-SIM polygon,
rectangle or line string is given to them, every cycle, as one static, exactly known disc per
*part* that **touches the part's closest point to the robot's estimated position** and lies
on the far side of it:

    c = closest point of the part to p,  n = (p − c)/‖p − c‖,  centre = c − R n,  radius R.

So the distance from the robot's estimate to the disc is exactly its distance to the shape
(the FIRAS repulsion at the robot's current position is the one of the true shape), and the
disc follows the closest point as the robot moves. Away from the robot the disc is only an
approximation; its radius ``R`` sets how: a convex polygon is one part with ``R`` its
circumscribed radius (the disc has the polygon's size, so a box met face on repels radially
and the robot slides round it instead of stalling against an infinite tangent plane); a line
string and a non-convex polygon's boundary are split into segments, each one part with
``R`` = half its length (a 20 m wall deviates from its disc by ``d²/2R`` = 0.2 m at 2 m
along it). Parts whose closest points coincide (the two segments meeting at a vertex the
robot faces) count once, so a corner does not repel twice.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._validation import as_float_array
from ..exceptions import ConfigurationError
from ..pfp import ObjectEstimate

__all__ = ["StaticShapes"]

FloatArray = NDArray[np.float64]

_ZERO_COV = np.zeros((4, 4))
_ZERO_COV.setflags(write=False)


@dataclass(frozen=True)
class _Part:
    geometry: object  # shapely geometry
    radius: float
    owner: str


class StaticShapes:
    """The static non-circular obstacles of a world, as per-cycle tangent discs.

    Parameters
    ----------
    geometries : sequence of (name, shapely geometry)
        Static ``Polygon`` or ``LineString`` geometries in world coordinates, with the
        names used in messages.
    min_radius : float
        Smallest disc radius [m] (a zero-length segment would otherwise give a point).

    Raises
    ------
    ConfigurationError
        A geometry that is neither a polygon nor a line string, or an empty one.
    """

    def __init__(self, geometries: list[tuple[str, object]], min_radius: float = 0.05) -> None:
        import shapely

        parts: list[_Part] = []
        for name, geom in geometries:
            kind = getattr(geom, "geom_type", type(geom).__name__)
            if getattr(geom, "is_empty", True):
                raise ConfigurationError(f"{name}: empty geometry")
            if kind == "Polygon" and _is_convex(geom):
                radius = _circumradius(geom)
                parts.append(_Part(geom, max(radius, min_radius), name))
            elif kind in ("Polygon", "LineString", "LinearRing"):
                ring = geom.exterior if kind == "Polygon" else geom
                xy = np.asarray(ring.coords, dtype=np.float64)[:, :2]
                for a, b in itertools.pairwise(xy):
                    seg = shapely.LineString([a, b])
                    half = 0.5 * float(np.hypot(*(b - a)))
                    parts.append(_Part(seg, max(half, min_radius), name))
            else:
                raise ConfigurationError(
                    f"{name}: a {kind} cannot be handled (polygons and line strings only)"
                )
        self._parts = parts
        self._geoms = np.array([p.geometry for p in parts], dtype=object)
        self._radii = np.array([p.radius for p in parts], dtype=np.float64)

    @property
    def num_parts(self) -> int:
        """Number of parts (a disc each, at most, per cycle)."""
        return len(self._parts)

    def closest_points(self, position: ArrayLike) -> FloatArray:
        """Closest point of every part to ``position``: shape ``(num_parts, 2)`` [m]."""
        import shapely

        p = as_float_array(position, "position", shape=(2,))
        if not self._parts:
            return np.zeros((0, 2))
        lines = shapely.shortest_line(self._geoms, shapely.Point(p))
        coords = shapely.get_coordinates(lines).reshape(-1, 2, 2)
        return coords[:, 0, :]

    def estimates(self, position: ArrayLike) -> list[ObjectEstimate]:
        """The discs for a robot estimated at ``position`` (shape (2,), [m]).

        Returns
        -------
        list of ObjectEstimate
            One static disc (zero velocity, zero covariance: walls are known) per part, the
            duplicates of a shared closest point removed; the distance from ``position`` to
            each disc equals its distance to the part.
        """
        p = as_float_array(position, "position", shape=(2,))
        c = self.closest_points(p)
        out: list[ObjectEstimate] = []
        seen: list[FloatArray] = []
        for ci, radius, part in zip(c, self._radii, self._parts, strict=True):
            if any(np.allclose(ci, s, atol=1e-9, rtol=0) for s in seen):
                continue
            seen.append(ci)
            d = p - ci
            dist = float(np.hypot(*d))
            if dist > 1e-12:
                n = d / dist
            else:  # touching: push away from the part's centre
                centre = np.asarray(part.geometry.centroid.coords[0], dtype=np.float64)
                away = p - centre
                norm = float(np.hypot(*away))
                n = away / norm if norm > 1e-12 else np.array([1.0, 0.0])
            centre = ci - radius * n
            state = np.array([centre[0], centre[1], 0.0, 0.0])
            out.append(ObjectEstimate(state, _ZERO_COV, radius))
        return out

    def distance(self, position: ArrayLike) -> float:
        """Distance from ``position`` to the nearest part [m] (``inf`` without parts)."""
        p = as_float_array(position, "position", shape=(2,))
        if not self._parts:
            return float("inf")
        return float(np.hypot(*(self.closest_points(p) - p).T).min())


def _is_convex(polygon: object) -> bool:
    return bool(abs(polygon.convex_hull.area - polygon.area) <= 1e-9 * max(polygon.area, 1.0))


def _circumradius(polygon: object) -> float:
    import shapely

    return float(shapely.minimum_bounding_radius(polygon))
