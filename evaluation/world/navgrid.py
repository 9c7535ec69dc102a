"""Navigation grid of a scene: occupancy, geodesic distance fields, shortest paths.

One collision rule serves the simulator, the grid and the oracle (:func:`collides`): the agent is
a disc of radius ``agent_radius`` on the floor and a position is blocked when the disc overlaps a
wall segment or an object's bounding circle (MiniWorld's own ``intersect`` test). A grid cell is
navigable when its centre is unblocked, it lies inside a room, and it belongs to the largest
connected region; cells also keep ``clearance`` (0.1 m) beyond the agent radius, so slivers of
free space narrower than ~0.2 m (between an object and a wall, say), which an agent with 15 degree
headings and 0.25 m steps cannot follow, are not on shortest paths. Distances use 16-neighbour
moves (orthogonal, diagonal and knight moves, costs 1, sqrt 2, sqrt 5 cells, no corner cutting),
within ~3% of the Euclidean shortest path, computed by Dijkstra from the goal (seeded from the
navigable cells within 0.5 m in straight, collision-free line of it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph

from evaluation.world.scenes import ObjectSpec, Scene
from flowdec.errors import ConfigError

#: 16-neighbour moves (di, dj) in cells and the cells each must keep free (no corner cutting).
_MOVES: list[tuple[int, int, float, tuple[tuple[int, int], ...]]] = []
for _di, _dj in [(1, 0), (0, 1), (1, 1), (1, -1), (2, 1), (1, 2), (2, -1), (1, -2)]:
    for _s in (1, -1):
        di, dj = _s * _di, _s * _dj
        if abs(di) + abs(dj) == 1:
            via: tuple[tuple[int, int], ...] = ()
        elif abs(di) == 1 and abs(dj) == 1:
            via = ((di, 0), (0, dj))
        elif abs(di) == 2:  # knight move: the two cells the segment passes between
            via = ((di // 2, 0), (di // 2, dj))
        else:
            via = ((0, dj // 2), (di, dj // 2))
        _MOVES.append((di, dj, math.hypot(di, dj), via))


def collides(
    points: np.ndarray, radius: float, segments: np.ndarray, circles: np.ndarray
) -> np.ndarray:
    """Whether a disc of ``radius`` at each point overlaps a wall segment or an object circle.

    Args:
        points: (N, 2) floor positions (x, z).
        radius: the agent's radius in metres.
        segments: (S, 2, 2) wall segments ((x0, z0), (x1, z1)).
        circles: (C, 3) object circles (x, z, r).
    Returns:
        (N,) bool, True where blocked (distance strictly below the sum of radii, as MiniWorld).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    out = np.zeros(len(p), dtype=bool)
    if len(segments):
        a = segments[None, :, 0, :]
        ab = segments[None, :, 1, :] - a
        ap = p[:, None, :] - a
        t = np.clip(np.sum(ap * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-12), 0, 1)
        closest = a + t[..., None] * ab
        dist = np.linalg.norm(p[:, None, :] - closest, axis=-1)
        out |= np.any(dist < radius, axis=1)
    if len(circles):
        d = np.linalg.norm(p[:, None, :] - circles[None, :, :2], axis=-1)
        out |= np.any(d < radius + circles[None, :, 2], axis=1)
    return out


#: Extra margin in metres that navigable cells keep beyond the agent radius.
NAV_CLEARANCE_M: float = 0.1


class NavGrid:
    """Occupancy grid of a :class:`Scene` with ``cell_size`` cells (default 0.1 m).

    Attributes:
        origin: (x, z) of the corner of cell (0, 0); cell (i, j) has centre
            origin + ((j + 0.5) * cell, (i + 0.5) * cell), i.e. rows are z, columns are x.
        navigable: (rows, cols) bool, free cells of the largest connected region.
        room_index: (rows, cols) int, the room of each cell (-1 outside every room).
    """

    def __init__(
        self,
        scene: Scene,
        cell_size: float = 0.1,
        agent_radius: float | None = None,
        clearance: float = NAV_CLEARANCE_M,
    ):
        if cell_size <= 0:
            raise ConfigError(f"cell_size must be positive, got {cell_size}")
        if clearance < 0:
            raise ConfigError(f"clearance must be >= 0, got {clearance}")
        self.clearance = float(clearance)
        self.scene = scene
        self.cell_size = float(cell_size)
        self.agent_radius = float(
            scene.config.agent_radius if agent_radius is None else agent_radius
        )
        self.segments = scene.wall_segments()
        self.circles = scene.object_circles()
        min_x, max_x, min_z, max_z = scene.bounds
        self.origin = np.array([min_x, min_z], dtype=np.float64)
        cols = int(math.ceil((max_x - min_x) / cell_size))
        rows = int(math.ceil((max_z - min_z) / cell_size))
        self.shape = (rows, cols)
        centres = self.cell_centres(np.arange(rows * cols))
        room_index = np.full(rows * cols, -1, dtype=np.int64)
        for room in sorted(scene.rooms, key=lambda r: not r.is_corridor):  # rooms win overlaps
            inside = (
                (centres[:, 0] > room.min_x)
                & (centres[:, 0] < room.max_x)
                & (centres[:, 1] > room.min_z)
                & (centres[:, 1] < room.max_z)
            )
            room_index[inside] = room.index
        free = room_index >= 0
        idx = np.flatnonzero(free)
        for chunk in np.array_split(idx, max(1, len(idx) // 4096)):
            free[chunk] = ~collides(
                centres[chunk], self.agent_radius + self.clearance, self.segments, self.circles
            )
        self.room_index = room_index.reshape(rows, cols)
        self._free_all = free.reshape(rows, cols)
        self._graph = self._build_graph(self._free_all)
        n_comp, labels = scipy.sparse.csgraph.connected_components(self._graph, directed=False)
        labels = np.where(free, labels, -1)
        counts = np.bincount(labels[labels >= 0], minlength=n_comp) if free.any() else [0]
        best = int(np.argmax(counts))
        self.navigable = (labels == best).reshape(rows, cols)
        self._graph = self._build_graph(self.navigable)

    # --- geometry -------------------------------------------------------------------------
    def blocked(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: the agent disc at each (x, z) point overlaps a wall or an object."""
        return collides(points, self.agent_radius, self.segments, self.circles)

    def cell_centres(self, flat_index: np.ndarray) -> np.ndarray:
        """(N, 2) world (x, z) centres of flat cell indices."""
        rows, cols = np.divmod(np.asarray(flat_index), self.shape[1])
        return self.origin + (np.stack([cols, rows], axis=-1) + 0.5) * self.cell_size

    def cell_of(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) integer (row, col) of the cells containing the (x, z) points (may be outside)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        cr = np.floor((p - self.origin) / self.cell_size).astype(np.int64)
        return cr[:, ::-1]

    def segment_free(
        self, a: np.ndarray, b: np.ndarray, step: float = 0.05, slack: float = 0.0
    ) -> bool:
        """Whether the agent can slide straight from ``a`` to ``b`` (x, z) without collision,
        with its radius reduced by ``slack`` metres."""
        a, b = np.asarray(a, float), np.asarray(b, float)
        n = max(2, int(math.ceil(np.linalg.norm(b - a) / step)) + 1)
        pts = a[None] + np.linspace(0, 1, n)[:, None] * (b - a)[None]
        hit = collides(pts, self.agent_radius - slack, self.segments, self.circles)
        return not bool(hit.any())

    def _build_graph(self, free: np.ndarray) -> scipy.sparse.csr_matrix:
        rows, cols = free.shape
        n = rows * cols
        src, dst, w = [], [], []
        ii, jj = np.nonzero(free)
        for di, dj, cost, via in _MOVES:
            i2, j2 = ii + di, jj + dj
            ok = (i2 >= 0) & (i2 < rows) & (j2 >= 0) & (j2 < cols)
            ok[ok] &= free[i2[ok], j2[ok]]
            for vi, vj in via:
                i3, j3 = ii + vi, jj + vj
                inside = (i3 >= 0) & (i3 < rows) & (j3 >= 0) & (j3 < cols)
                ok &= inside
                ok[ok] &= free[i3[ok], j3[ok]]
            src.append(ii[ok] * cols + jj[ok])
            dst.append(i2[ok] * cols + j2[ok])
            w.append(np.full(int(ok.sum()), cost * self.cell_size))
        src_a = np.concatenate(src) if src else np.zeros(0, int)
        dst_a = np.concatenate(dst) if dst else np.zeros(0, int)
        w_a = np.concatenate(w) if w else np.zeros(0)
        return scipy.sparse.csr_matrix((w_a, (src_a, dst_a)), shape=(n, n))

    # --- queries --------------------------------------------------------------------------
    def is_connected(self) -> bool:
        """Every room and corridor has navigable cells in the one connected region."""
        present = set(np.unique(self.room_index[self.navigable]).tolist())
        return all(r.index in present for r in self.scene.rooms)

    def navigable_centres(self) -> np.ndarray:
        """(M, 2) (x, z) centres of all navigable cells, in row-major order."""
        return self.cell_centres(np.flatnonzero(self.navigable.ravel()))

    def goal_cell_for(self, obj: ObjectSpec) -> np.ndarray | None:
        """(x, z) of the navigable cell nearest to an object ("next to the red box"), or None
        when none lies within 0.35 m of the closest the agent can get."""
        centres = self.navigable_centres()
        if not len(centres):
            return None
        d = np.linalg.norm(centres - np.asarray(obj.position), axis=1)
        k = int(np.argmin(d))
        if d[k] > obj.radius + self.agent_radius + 0.35:
            return None
        return centres[k]

    def has_goal_cell(self, obj: ObjectSpec) -> bool:
        return self.goal_cell_for(obj) is not None

    def distance_field(self, goal: np.ndarray) -> DistanceField:
        """Geodesic distance from every navigable cell to the (x, z) ``goal`` (Dijkstra)."""
        goal = np.asarray(goal, dtype=np.float64).reshape(2)
        rows, cols = self.shape
        n = rows * cols
        cell = self.cell_of(goal[None])[0]
        r0, c0 = cell
        seeds, seed_w = [], []
        for i in range(r0 - 5, r0 + 6):
            for j in range(c0 - 5, c0 + 6):
                if 0 <= i < rows and 0 <= j < cols and self.navigable[i, j]:
                    centre = self.cell_centres(np.array([i * cols + j]))[0]
                    d = float(np.linalg.norm(centre - goal))
                    # slack: a goal rounded to 0.1 mm may touch a wall by a hair
                    if d <= 0.5 and self.segment_free(goal, centre, slack=0.01):
                        seeds.append(i * cols + j)
                        seed_w.append(d)
        if not seeds:
            raise ConfigError(
                f"goal {goal.tolist()} is not on the navigable grid of {self.scene.scene_id}"
            )
        graph = scipy.sparse.vstack(
            [
                scipy.sparse.hstack([self._graph, scipy.sparse.csr_matrix((n, 1))]),
                scipy.sparse.csr_matrix(
                    (np.asarray(seed_w) + 1e-9, (np.zeros(len(seeds), int), np.asarray(seeds))),
                    shape=(1, n + 1),
                ),
            ]
        ).tocsr()
        # the grid graph is symmetric: distances from the virtual goal node are distances to it
        dist, pred = scipy.sparse.csgraph.dijkstra(
            graph, directed=True, indices=n, return_predecessors=True
        )
        return DistanceField(self, goal, dist[:n].reshape(rows, cols), pred[:n])


@dataclass(frozen=True)
class DistanceField:
    """Geodesic distances to one goal. ``values`` is (rows, cols) metres, inf where unreachable."""

    grid: NavGrid
    goal: np.ndarray
    values: np.ndarray
    predecessors: np.ndarray

    def __call__(self, points: np.ndarray, fallback: bool = True) -> np.ndarray:
        """(N,) geodesic distance from (x, z) points: min over nearby cells of cell distance plus
        the straight step to the cell, in a 5x5 window (0.2 m), then, with ``fallback``, an 11x11
        one (0.5 m, never across a wall: cells on both sides of one are >= 0.7 m apart) for points
        in the clearance margin; inf when no reachable cell is near."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        out = self._window_min(p, 2)
        if fallback and not np.all(np.isfinite(out)):
            far = ~np.isfinite(out)
            out[far] = self._window_min(p[far], 5)
        direct = np.linalg.norm(p - self.goal[None], axis=1)
        return np.where(direct < 0.3, np.minimum(out, direct), out)

    def _window_min(self, p: np.ndarray, half: int) -> np.ndarray:
        g = self.grid
        rows, cols = g.shape
        rc = g.cell_of(p)
        off = np.arange(-half, half + 1)
        ri = rc[:, 0, None, None] + off[None, :, None]
        ci = rc[:, 1, None, None] + off[None, None, :]
        ri, ci = np.broadcast_arrays(ri, ci)
        inside = (ri >= 0) & (ri < rows) & (ci >= 0) & (ci < cols)
        ri_c, ci_c = np.clip(ri, 0, rows - 1), np.clip(ci, 0, cols - 1)
        vals = np.where(inside, self.values[ri_c, ci_c], np.inf)
        centres = g.origin + (np.stack([ci_c, ri_c], axis=-1) + 0.5) * g.cell_size
        step = np.linalg.norm(centres - p[:, None, None, :], axis=-1)
        return np.min((vals + step).reshape(len(p), -1), axis=1)

    def path_from(self, start: np.ndarray) -> np.ndarray:
        """(M, 2) shortest grid path from the (x, z) ``start`` to the goal, both ends included."""
        g = self.grid
        start = np.asarray(start, dtype=np.float64).reshape(2)
        rows, cols = g.shape
        r0, c0 = g.cell_of(start[None])[0]
        best, best_v = None, np.inf
        for i in range(max(0, r0 - 5), min(rows, r0 + 6)):
            for j in range(max(0, c0 - 5), min(cols, c0 + 6)):
                v = self.values[i, j]
                if np.isfinite(v):
                    c = g.cell_centres(np.array([i * cols + j]))[0]
                    v = v + np.linalg.norm(c - start)
                    if v < best_v:
                        best, best_v = i * cols + j, v
        if best is None:
            raise ConfigError(f"start {start.tolist()} cannot reach the goal")
        chain = []
        node = best
        n = rows * cols
        while 0 <= node < n:
            chain.append(node)
            node = int(self.predecessors[node])
        pts = [start, *g.cell_centres(np.asarray(chain)), self.goal]
        return np.asarray(pts)

    def smoothed_path_from(self, start: np.ndarray) -> np.ndarray:
        """(K, 2) the shortest path pulled taut: the start, the corners it turns at, the goal."""
        dense = self.path_from(start)
        g = self.grid
        out = [dense[0]]
        i = 0
        while i < len(dense) - 1:
            j = len(dense) - 1
            while j > i + 1 and not g.segment_free(dense[i], dense[j], slack=-g.clearance / 2):
                j -= 1
            out.append(dense[j])
            i = j
        return np.asarray(out)
