"""What the operator is drawing on the sample: a polygon ROI, a polyline or a box.

Pure state with validation, no viser: vertices are stage-frame points (mm) that came
from picking. A polygon is closed explicitly and then takes no more vertices; a box is
two opposite corners. Every refusal is a ``DrawingError`` that says why, and leaves the
drawing as it was.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
import shapely

MODES = ("polygon", "polyline", "box")
MAX_VERTICES = 200
MIN_SEPARATION_MM = 0.2


class DrawingError(ValueError):
    """A vertex or an action the drawing refuses (and did not apply)."""


@dataclass
class Drawing:
    """The shape being drawn: ``mode`` is one of ``MODES``; vertices (x, y, z) mm."""

    mode: str = "polygon"
    vertices: list[tuple[float, float, float]] = field(default_factory=list)
    closed: bool = False

    def set_mode(self, mode: str) -> None:
        """Switch what is drawn; clears the vertices."""
        if mode not in MODES:
            raise DrawingError(f"unknown drawing mode {mode!r}; one of {', '.join(MODES)}")
        self.mode = mode
        self.clear()

    def add(self, xyz_mm: tuple[float, float, float]) -> None:
        """Append a vertex (a box keeps its last two corners)."""
        point = tuple(float(c) for c in xyz_mm)
        if len(point) != 3 or not all(np.isfinite(point)):
            raise DrawingError(f"a vertex needs three finite coordinates, got {xyz_mm!r}")
        if self.closed:
            raise DrawingError("the polygon is closed; undo or clear it to change it")
        if len(self.vertices) >= MAX_VERTICES:
            raise DrawingError(f"a drawing has at most {MAX_VERTICES} vertices")
        if self.vertices:
            gap = float(np.hypot(point[0] - self.vertices[-1][0], point[1] - self.vertices[-1][1]))
            if gap < MIN_SEPARATION_MM:
                raise DrawingError(
                    f"the vertex is {gap:.2f} mm from the last one "
                    f"(at least {MIN_SEPARATION_MM} mm apart)"
                )
        if self.mode == "box" and len(self.vertices) == 2:
            self.vertices = [self.vertices[1]]
        if self.mode == "polygon" and len(self.vertices) >= 3:
            candidate = [(v[0], v[1]) for v in self.vertices] + [(point[0], point[1])]
            if not shapely.LineString(candidate).is_simple:
                raise DrawingError("that vertex would make the outline cross itself")
        self.vertices.append(point)  # type: ignore[arg-type]

    def set_box(
        self, corner_a: tuple[float, float, float], corner_b: tuple[float, float, float]
    ) -> None:
        """A box from two opposite corners (a rectangle select)."""
        self.set_mode("box")
        self.add(corner_a)
        try:
            self.add(corner_b)
        except DrawingError:
            self.clear()
            raise

    def undo(self) -> None:
        """Remove the last vertex (reopens a closed polygon first)."""
        if self.closed:
            self.closed = False
            return
        if not self.vertices:
            raise DrawingError("nothing to undo")
        self.vertices.pop()

    def clear(self) -> None:
        """Forget every vertex."""
        self.vertices = []
        self.closed = False

    def close(self) -> None:
        """Close the polygon: at least three vertices enclosing an area, not crossing."""
        if self.mode != "polygon":
            raise DrawingError(f"only a polygon is closed (this is a {self.mode})")
        if self.closed:
            raise DrawingError("the polygon is already closed")
        polygon = self._polygon()
        if polygon is None:
            raise DrawingError(f"a polygon needs at least 3 vertices, it has {len(self.vertices)}")
        if not polygon.is_valid:
            raise DrawingError("the outline crosses itself; undo a vertex or clear it")
        if polygon.area < 1.0:
            raise DrawingError(f"the polygon encloses {polygon.area:.2f} mm² (at least 1 mm²)")
        self.closed = True

    def _polygon(self) -> shapely.Polygon | None:
        if len(self.vertices) < 3:
            return None
        return shapely.Polygon([(v[0], v[1]) for v in self.vertices])

    @property
    def ready(self) -> bool:
        """Whether the drawing is complete enough to plan on."""
        if self.mode == "polygon":
            return self.closed
        if self.mode == "box":
            return len(self.vertices) == 2
        return len(self.vertices) >= 2

    def roi_xy_mm(self) -> npt.NDArray[np.float64]:
        """The ROI outline (K, 2) mm: the polygon, or the box's four corners."""
        if self.mode == "polyline":
            raise DrawingError("a polyline is not an ROI; draw a polygon or a box")
        if not self.ready:
            raise DrawingError(
                "close the polygon first" if self.mode == "polygon" else "a box needs 2 corners"
            )
        if self.mode == "box":
            (x0, y0, _), (x1, y1, _) = self.vertices
            if abs(x1 - x0) < 1.0 or abs(y1 - y0) < 1.0:
                raise DrawingError("the box is thinner than 1 mm; drag a larger rectangle")
            return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)
        return np.array([(v[0], v[1]) for v in self.vertices], dtype=np.float64)

    def line_xy_mm(self) -> npt.NDArray[np.float64]:
        """The polyline's vertices (K, 2) mm."""
        if self.mode != "polyline":
            raise DrawingError(f"this is a {self.mode}, not a polyline")
        if len(self.vertices) < 2:
            raise DrawingError("a polyline needs at least 2 vertices")
        return np.array([(v[0], v[1]) for v in self.vertices], dtype=np.float64)

    def outline_mm(self) -> npt.NDArray[np.float64]:
        """What to draw in 3D: vertices (K, 3) mm, the first repeated when closed."""
        if not self.vertices:
            return np.zeros((0, 3))
        points = np.array(self.vertices, dtype=np.float64)
        if self.mode == "box" and len(self.vertices) == 2:
            (x0, y0, z0), (x1, y1, z1) = self.vertices
            z = max(z0, z1)
            points = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]])
            return np.vstack([points, points[:1]])
        if self.closed:
            return np.vstack([points, points[:1]])
        return points
