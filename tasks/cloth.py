"""Procedural cloth meshes: square towel, rectangle, T-shirt and trousers.

Every kind is cut from one regular grid. A grid cell is kept when it lies inside the garment
outline, and each kept cell becomes two triangles whose diagonal alternates in a checkerboard
((row + col) % 2), because a mesh whose diagonals all run one way creases in a jagged line when
folded across them. Unused grid nodes are dropped. Vertices are ordered row by row (y ascending,
then x ascending), lie at z = 0 and are centred so that their mean xy is the origin. +y is the
top of the cloth (towel top edge, T-shirt collar, trousers waist) and +x its right seen from above.

The square towel is the exception. A regular grid has straight lines of edges along its diagonals, and a
crease along such a line is much cheaper in bending than one across triangles, so a corner fold snapped to
the nearest one: a corner placed 3 cm to the side of its target slid 23-31 mm back after release, to within
1 mm of where the oracle's corner lay, and 3 mm of noise left it within 1 mm too (8 placement directions x
3 instances, arm mode; the numbers in this paragraph and the next were measured on the pattern before it
was made symmetric). So the towel keeps its boundary and its two diagonals (the creases of the triangle
fold, which must stay crisp) straight and on the grid, moves every other vertex by up to 0.3 of a cell in a
fixed pseudo-random pattern and triangulates each quarter between the diagonals by Delaunay. A crease
elsewhere then costs the same in every direction and position: the same offset corner stays 23-33 mm away
from the oracle's, and 3 mm of noise moves it 2-5 mm. The pattern is the same after a quarter turn
(`_symmetric_offsets`), so every corner lies in the same mesh.

A crease across flat triangles cannot fold without stretching them, so such a crease stores elastic energy
that the towel's light weight cannot hold by friction: folded corners slid open after release. Two
factors on the material (tasks.scene) let it lie: a quarter of the bending stiffness at the same in-plane
stiffness (`ClothMesh.bending_scale`), then half the Young's modulus (`ClothMesh.young_scale`): half the
material's in-plane and an eighth of its bending stiffness. With the bending
factor alone, a corner folded with 3 mm of noise in its pick and place ended 13-49 mm from the oracle's in
5 of 72 moves (arm mode, instances 0-3, 6 draws per move), and in picker mode an oracle corner fold slid
67-84 mm open in 5 of 8 instances; with both, 1 of 108 moves (instances 0-5; 19 mm) and none of the 8
(every corner within 13 mm of its place point).

Sizes and proportion ranges drawn by `make_cloth` (metres; outlines snap to whole grid cells):

- square: side U(0.28, 0.32); always 15 x 15 vertices (spacing side / 14).
- rectangle: long side U(0.30, 0.32) along x with 15 vertices, side ratio U(0.7, 0.9) kept exactly;
  an even number of cells near 14 * ratio along y, so the y spacing differs from `spacing` (the x one) by < 8 %.
- tshirt: body width U(0.26, 0.30), body length U(0.28, 0.35), each sleeve U(0.07, 0.10) long
  (overall width 0.40-0.50, 0.38-0.52 once snapped) and U(0.08, 0.12) high, straight out and
  flush with the shoulder line; neck notch U(0.08, 0.11) wide, one cell deep. Left-right symmetric.
- trousers: waist width U(0.28, 0.34), length U(0.40, 0.50), rise (waist to crotch) U(0.09, 0.12);
  two straight legs separated by a two-cell gap. Left-right symmetric.

Garment spacing is chosen per instance so that the mesh holds about `_TSHIRT_VERTICES` or
`_TROUSERS_VERTICES` vertices whatever its drawn size (T-shirt 180-215 vertices at a spacing of
0.023-0.027 m, trousers 232-272 at 0.022-0.027 m): the simulator's cost grows with vertex count.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

CLOTH_KINDS = ("square", "rectangle", "tshirt", "trousers")

# An even number of cells per side: then the rectangle's checkerboard is mirror-symmetric, every corner
# vertex belongs to two triangles (a corner held by a single triangle flips over and stretches 35 % when
# folded) and the towel's centre is a vertex. 15 x 15 keeps the spacing close to the garments' 0.02 m.
_TOWEL_VERTICES_PER_SIDE = 15
_SQUARE_JITTER = 0.3          # of a cell: how far the towel's free vertices move off the grid
_SQUARE_MESH_SEED = 20261215
_SQUARE_BENDING_SCALE = 0.25
_SQUARE_YOUNG_SCALE = 0.5
# Vertices aimed at per garment; cell rounding puts actual counts within about 10 % of these.
# The T-shirt's 200 (not the trousers' 250): at 250 the short sleeve folded onto the body tucked up to
# 30 % of itself under the body's layer (2 of 16 instances), at 200 none did, and its steps cost less.
# The trousers keep 250: at 200 their grasped points settled a median 11 mm from the target, not 3 mm.
_TSHIRT_VERTICES = 200
_TROUSERS_VERTICES = 250


@dataclass(frozen=True, eq=False)  # eq=False: field-wise == on arrays would raise, not compare
class ClothMesh:
    """A flat triangle mesh of one cloth at rest.

    vertices: (N, 3) float64 rest positions in metres (z == 0 until `transformed` moves them).
    triangles: (F, 3) int32 vertex indices, counter-clockwise seen from +z.
    keypoints: semantic name -> vertex index (the particles the oracle picks and places).
    spacing: grid edge length in metres along x (along y too, except for the rectangle); for the towel,
        whose free vertices are jittered off the grid, the grid's nominal spacing.
    bending_scale: factor on the material's bending stiffness at the same in-plane stiffness, which this
        mesh's creases need (tasks.scene).
    young_scale: factor on the material's Young's modulus, so on stretching and bending alike; the towel's
        shell has half the material's in-plane stiffness and an eighth (0.5 x 0.25) of its bending stiffness.
    The arrays are stored as private read-only copies: `frozen` alone would not stop in-place
    edits of an array shared between environments.
    """

    kind: str
    vertices: np.ndarray
    triangles: np.ndarray
    keypoints: dict[str, int]
    spacing: float
    bending_scale: float = 1.0
    young_scale: float = 1.0

    def __post_init__(self) -> None:
        for name, dtype in (("vertices", np.float64), ("triangles", np.int32)):
            array = np.array(getattr(self, name), dtype=dtype)  # always a copy
            array.setflags(write=False)
            object.__setattr__(self, name, array)
        object.__setattr__(self, "keypoints", dict(self.keypoints))

    def edges(self) -> np.ndarray:
        """(E, 2) int32 unique undirected triangle edges, each row sorted ascending."""
        return self._edge_uses()[0]

    def outline_vertices(self) -> frozenset[int]:
        """Vertices on the cloth's outline: the ends of edges that only one triangle uses."""
        edges, uses = self._edge_uses()
        return frozenset(int(v) for v in edges[uses == 1].ravel())

    def _edge_uses(self) -> tuple[np.ndarray, np.ndarray]:
        """`edges()` and how many triangles use each."""
        pairs = np.sort(self.triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        edges, uses = np.unique(pairs, axis=0, return_counts=True)
        return edges.astype(np.int32), uses

    def rest_lengths(self) -> np.ndarray:
        """(E,) length in metres of each row of `edges()` in this mesh's positions."""
        e = self.edges()
        return np.linalg.norm(self.vertices[e[:, 1]] - self.vertices[e[:, 0]], axis=1)

    def transformed(self, angle_rad: float, offset_xy: tuple[float, float]) -> ClothMesh:
        """Copy rotated by angle_rad about the z axis through the origin, then shifted by offset_xy.

        Triangles and keypoints are unchanged: a pose change does not relabel particles.
        """
        c, s = np.cos(angle_rad), np.sin(angle_rad)
        rotation = np.array([[c, -s], [s, c]])
        vertices = self.vertices.copy()
        vertices[:, :2] = vertices[:, :2] @ rotation.T + np.asarray(offset_xy, dtype=np.float64)
        return dataclasses.replace(self, vertices=vertices)


def _grid_mesh(
    kind: str, keep: np.ndarray, hx: float, hy: float, keypoint_nodes: dict[str, tuple[int, int]]
) -> ClothMesh:
    """Mesh from a (rows, cols) boolean mask of kept cells; keypoints given as (row, col) nodes.

    Cell (r, c) spans grid nodes r..r+1 (y) and c..c+1 (x); node (r, c) sits at (c * hx, r * hy).
    """
    rows, cols = keep.shape
    used = np.zeros((rows + 1, cols + 1), dtype=bool)  # a node is used by any of its <= 4 cells
    for dr, dc in ((0, 0), (0, 1), (1, 0), (1, 1)):
        used[dr : dr + rows, dc : dc + cols] |= keep
    index = np.full(used.shape, -1, dtype=np.int64)
    index[used] = np.arange(np.count_nonzero(used))  # boolean assignment runs row-major

    node_r, node_c = np.nonzero(used)
    xy = np.column_stack([node_c * hx, node_r * hy]).astype(np.float64)
    xy -= xy.mean(axis=0)
    vertices = np.column_stack([xy, np.zeros(len(xy))])

    r, c = np.nonzero(keep)
    bl, br = index[r, c], index[r, c + 1]
    tl, tr = index[r + 1, c], index[r + 1, c + 1]
    rising = (r + c) % 2 == 0  # diagonal bottom-left -> top-right, else the other one
    # A convex outline corner (a node of a single cell) held by one triangle flips over when it is
    # picked: give such a corner's cell the diagonal through it, whatever the checkerboard says.
    cells_at_node = np.zeros((rows + 1, cols + 1), dtype=np.int64)
    for dr, dc in ((0, 0), (0, 1), (1, 0), (1, 1)):
        cells_at_node[dr : dr + rows, dc : dc + cols] += keep
    lone = cells_at_node == 1
    rising = np.where(lone[r, c] | lone[r + 1, c + 1], True, rising)
    rising = np.where(lone[r, c + 1] | lone[r + 1, c], False, rising)[:, None]
    first = np.where(rising, np.column_stack([bl, br, tr]), np.column_stack([bl, br, tl]))
    second = np.where(rising, np.column_stack([bl, tr, tl]), np.column_stack([br, tr, tl]))
    triangles = np.stack([first, second], axis=1).reshape(-1, 3).astype(np.int32)

    keypoints = {name: int(index[node]) for name, node in keypoint_nodes.items()}
    if min(keypoints.values()) < 0:  # a builder bug: a keypoint on a dropped node
        raise RuntimeError(f"{kind} keypoints off the mesh: {keypoints}")
    return ClothMesh(kind, vertices, triangles, keypoints, float(hx))


def _towel_keypoints(n_rows: int, n_cols: int) -> dict[str, tuple[int, int]]:
    """Row-major 3x3 keypoint grid (docs/reference.md §1: order 0..8) of a full n_rows x n_cols vertex grid.

    Middles use node n // 2, the deterministic nearest-to-midpoint choice for even counts.
    """
    ys = {"top": n_rows - 1, "": n_rows // 2, "bottom": 0}
    xs = {"left": 0, "": n_cols // 2, "right": n_cols - 1}
    nodes = {}
    for y_name, r in ys.items():
        for x_name, c in xs.items():
            name = "_".join(p for p in (y_name, x_name) if p) or "centre"
            nodes[name] = (r, c)
    return nodes


def square_cloth(side: float = 0.30) -> ClothMesh:
    """The square towel: 15 x 15 vertices over side x side metres, irregular but for its boundary and
    diagonals (module docstring)."""
    n = _TOWEL_VERTICES_PER_SIDE
    keep = np.ones((n - 1, n - 1), dtype=bool)
    h = side / (n - 1)
    grid = _grid_mesh("square", keep, h, h, _towel_keypoints(n, n))
    return _irregular_between_diagonals(grid, n, h)


def _signed_areas(xy: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    a, b, c = (xy[triangles[:, k]] for k in range(3))
    return 0.5 * ((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])


def _symmetric_offsets(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n * n, 2) offsets in [-1, 1] for the nodes of an n x n grid (row-major, n odd) that quarter turns
    about the centre map onto each other, drawn for one quadrant of it.

    One fixed pattern for every towel, so the mesh is the same whatever the instance (only its size
    changes); one that looks the same from every corner, so that every corner folds in the same mesh.
    Drawn for the whole square, the pattern gave each corner a crease of its own, and in each of 13
    patterns tried one corner's fold was bistable: with this seed's whole-square pattern the oracle's
    top-right corner sprang 12-14 mm back after release, but stayed where it was put 4 mm farther (the
    fold then differed by 12 mm); under 3 mm of noise 13 of the 15 corner moves that failed over 150
    episodes were that corner (with pattern 4, all 6 were the bottom-left one). Quarter turns only, no
    mirrors: a mesh mirror-symmetric about a diagonal lays the triangle fold's flap vertex over vertex on
    the layer beneath, and 1.5 mm of noise then failed 3 of 60 second diagonal folds (none before).
    """
    if n % 2 == 0:
        raise ValueError(f"a symmetric pattern needs an odd number of nodes per side (a centre node), got {n}")
    m = (n - 1) // 2
    canonical = rng.uniform(-1.0, 1.0, size=(m + 1, m + 1, 2))   # [x, y] of the quadrant x > 0, y >= 0
    row, col = np.divmod(np.arange(n * n), n)
    x, y = col - m, row - m
    offsets = np.zeros((n * n, 2))
    for turns in range(4):
        # The nodes that `turns` quarter turns bring from the canonical quadrant: un-turn them to find
        # their canonical node, and turn that node's offset with them.
        u, v = x, y
        for _ in range(turns):
            u, v = v, -u          # a quarter turn clockwise: the inverse of (u, v) -> (-v, u)
        here = (u > 0) & (v >= 0)
        offset = canonical[u[here], v[here]]
        for _ in range(turns):
            offset = np.column_stack([-offset[:, 1], offset[:, 0]])   # a quarter turn anticlockwise
        offsets[here] = offset
    return offsets


def _irregular_between_diagonals(grid: ClothMesh, n: int, h: float) -> ClothMesh:
    """The n x n grid `grid` (row-major nodes) with its interior vertices off the diagonals jittered and
    each quarter between the diagonals triangulated by Delaunay."""
    from scipy.spatial import Delaunay

    row, col = np.divmod(np.arange(n * n), n)
    along = col - row                 # 0 on the diagonal bottom-left -> top-right
    across = col + row - (n - 1)      # 0 on the other one
    fixed = (along == 0) | (across == 0) | (row % (n - 1) == 0) | (col % (n - 1) == 0)
    # A vertex next to a diagonal is 0.71 cells from it and moves at most 0.42: it stays in its quarter.
    offsets = _symmetric_offsets(n, np.random.default_rng(_SQUARE_MESH_SEED)) * _SQUARE_JITTER * h
    xy = grid.vertices[:, :2] + np.where(fixed[:, None], 0.0, offsets)
    xy -= xy.mean(axis=0)
    # Each quarter is a convex triangle, so the Delaunay triangulation of the vertices in or on it
    # covers exactly it, and the diagonals (its sides) stay edges.
    quarters = ((along >= 0) & (across <= 0), (along >= 0) & (across >= 0),
                (along <= 0) & (across >= 0), (along <= 0) & (across <= 0))
    triangles = np.concatenate([np.nonzero(q)[0][Delaunay(xy[q]).simplices] for q in quarters])
    clockwise = _signed_areas(xy, triangles) < 0
    triangles[clockwise] = triangles[clockwise][:, [0, 2, 1]]
    areas = _signed_areas(xy, triangles)
    side = h * (n - 1)
    if abs(areas.sum() - side * side) > 1e-9 or areas.min() <= 1e-3 * h * h or len(np.unique(triangles)) != n * n:
        raise RuntimeError("the towel's triangulation does not cover the square exactly once")  # a builder bug
    vertices = np.column_stack([xy, np.zeros(n * n)])
    return ClothMesh("square", vertices, triangles.astype(np.int32), grid.keypoints, grid.spacing,
                     bending_scale=_SQUARE_BENDING_SCALE, young_scale=_SQUARE_YOUNG_SCALE)


def _rectangle_cloth(long_side: float, ratio: float) -> ClothMesh:
    """Long side along x with 15 vertices; rows chosen so the y spacing nearly matches x's."""
    cols = _TOWEL_VERTICES_PER_SIDE - 1
    rows = _even_cells(cols * ratio, 1.0)  # 10 or 12 rows for ratios 0.7-0.9
    keep = np.ones((rows, cols), dtype=bool)
    hx, hy = long_side / cols, ratio * long_side / rows  # the ratio stays exact, cells not square
    return _grid_mesh("rectangle", keep, hx, hy, _towel_keypoints(rows + 1, cols + 1))


def _spacing_for_vertices(area: float, boundary: float, n_vertices: int) -> float:
    """Grid spacing h at which an outline holds about n_vertices = area / h^2 + boundary / h + 1 nodes.

    For an a x b-cell rectangle that count is exact, (a + 1)(b + 1), with boundary = half the
    perimeter; callers pass the terms of their own outline. Solved as a quadratic in 1 / h.
    """
    inv_h = (-boundary + np.sqrt(boundary**2 + 4.0 * area * (n_vertices - 1))) / (2.0 * area)
    return float(1.0 / inv_h)


def _cells(length: float, h: float, minimum: int = 1) -> int:
    return max(minimum, round(length / h))


def _even_cells(length: float, h: float, minimum: int = 2) -> int:
    """Even cell count, so a left-right symmetric outline has a node on its centre line."""
    return max(minimum, 2 * round(length / (2.0 * h)))


def _tshirt(
    body_width: float, body_length: float, sleeve_length: float, sleeve_height: float, neck_width: float
) -> ClothMesh:
    """Body rectangle, a sleeve out from each shoulder, neck notch one cell deep (sizes in metres)."""
    # Body (b + 1)(l + 1) nodes plus each sleeve s (sh + 1); the neck notch removes a handful.
    h = _spacing_for_vertices(
        body_width * body_length + 2.0 * sleeve_length * sleeve_height,
        body_width + body_length + 2.0 * sleeve_length,
        _TSHIRT_VERTICES,
    )
    # Snap the overall width (the largest dimension) rather than each sleeve, so rounding errors
    # do not add up across body and sleeves; both widths are even, so the sleeves match.
    body_c = _even_cells(body_width, h, 6)
    sleeve_c = max(1, (_even_cells(body_width + 2.0 * sleeve_length, h) - body_c) // 2)
    rows = _cells(body_length, h, 4)
    sleeve_r = min(_cells(sleeve_height, h, 2), rows - 2)  # leave a side seam below the armpit
    neck_c = min(_even_cells(neck_width, h), body_c - 4)  # keep two cells of shoulder each side
    left, right = sleeve_c, sleeve_c + body_c  # body edges, as node columns
    centre = left + body_c // 2

    keep = np.zeros((rows, body_c + 2 * sleeve_c), dtype=bool)
    keep[:, left:right] = True
    keep[rows - sleeve_r :, :] = True
    keep[rows - 1, centre - neck_c // 2 : centre + neck_c // 2] = False

    tip_r = rows - sleeve_r  # the sleeve's bottom edge, where its outer corner is picked
    # Mirror each tip across its side seam; clamp to its own half of the body so targets differ.
    left_target = min(left + sleeve_c, centre - 1)
    right_target = max(right - sleeve_c, centre + 1)
    nodes = {
        "left_sleeve_tip": (tip_r, 0),
        "right_sleeve_tip": (tip_r, right + sleeve_c),
        "left_sleeve_target": (tip_r, left_target),
        "right_sleeve_target": (tip_r, right_target),
        "bottom_left": (0, left),
        "bottom_right": (0, right),
        "left_shoulder": (rows, left),
        "right_shoulder": (rows, right),
        "collar": (rows - 1, centre),  # bottom of the neck notch
    }
    return _grid_mesh("tshirt", keep, h, h, nodes)


def _trousers(waist_width: float, length: float, rise: float) -> ClothMesh:
    """Full-width band from the waist down to the crotch, then two straight legs (sizes in metres)."""
    gap = 2  # crotch gap in cells: the smallest even width, so the crotch node is on the centre line
    # A full c x r-cell rectangle has (c + 1)(r + 1) nodes; a two-cell gap down the legs removes
    # one node per leg row, leaving c r + c + rise_rows + 1.
    h = _spacing_for_vertices(waist_width * length, waist_width + rise, _TROUSERS_VERTICES)
    cols = _even_cells(waist_width, h, gap + 2)
    rows = _cells(length, h, 4)
    rise_r = min(_cells(rise, h, 2), rows - 2)
    leg_c = (cols - gap) // 2
    crotch_r = rows - rise_r

    keep = np.ones((rows, cols), dtype=bool)
    keep[:crotch_r, leg_c : leg_c + gap] = False
    nodes = {
        "waist_left": (rows, 0),
        "waist_right": (rows, cols),
        "waist_centre": (rows, cols // 2),
        "left_hem_outer": (0, 0),
        "left_hem_inner": (0, leg_c),
        "right_hem_inner": (0, leg_c + gap),
        "right_hem_outer": (0, cols),
        "crotch": (crotch_r, cols // 2),
    }
    return _grid_mesh("trousers", keep, h, h, nodes)


def make_cloth(kind: str, rng: np.random.Generator) -> ClothMesh:
    """Draws one random instance of the given kind (proportions randomised, ranges in module doc).

    The draws use only `rng`, in a fixed order, so the same generator state gives identical arrays.
    """
    if kind == "square":
        return square_cloth(rng.uniform(0.28, 0.32))
    if kind == "rectangle":
        return _rectangle_cloth(rng.uniform(0.30, 0.32), rng.uniform(0.7, 0.9))
    if kind == "tshirt":
        body_width, body_length = rng.uniform(0.26, 0.30), rng.uniform(0.28, 0.35)
        sleeve_length, sleeve_height = rng.uniform(0.07, 0.10), rng.uniform(0.08, 0.12)
        return _tshirt(body_width, body_length, sleeve_length, sleeve_height, rng.uniform(0.08, 0.11))
    if kind == "trousers":
        return _trousers(rng.uniform(0.28, 0.34), rng.uniform(0.40, 0.50), rng.uniform(0.09, 0.12))
    raise ValueError(f"unknown cloth kind {kind!r}; expected one of {', '.join(CLOTH_KINDS)}")
