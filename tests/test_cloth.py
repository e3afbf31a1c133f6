"""Tests for the procedural cloth meshes in tasks.cloth (fixed seeds, well under a second each)."""

from __future__ import annotations

import numpy as np
import pytest

from tasks.cloth import CLOTH_KINDS, ClothMesh, make_cloth, square_cloth

SEEDS = range(12)  # fixed: a failure must reproduce on the next run
TOWEL_KEYPOINTS = (
    "top_left", "top", "top_right", "left", "centre", "right", "bottom_left", "bottom", "bottom_right"
)
EXPECTED_KEYPOINTS = {
    "square": TOWEL_KEYPOINTS,
    "rectangle": TOWEL_KEYPOINTS,
    "tshirt": (
        "left_sleeve_tip", "right_sleeve_tip", "left_sleeve_target", "right_sleeve_target",
        "bottom_left", "bottom_right", "left_shoulder", "right_shoulder", "collar",
    ),
    "trousers": (
        "waist_left", "waist_right", "waist_centre", "left_hem_outer", "left_hem_inner",
        "right_hem_outer", "right_hem_inner", "crotch",
    ),
}
VERTEX_RANGES = {"square": (225, 225), "rectangle": (165, 195), "tshirt": (170, 230), "trousers": (215, 290)}
EPS = 1e-9


def meshes(kind: str) -> list[ClothMesh]:
    return [make_cloth(kind, np.random.default_rng(seed)) for seed in SEEDS]


def grid_spacings(mesh: ClothMesh) -> tuple[float, float]:
    """(hx, hy) of an axis-aligned grid mesh: extent over the number of distinct coordinates - 1.

    Every grid column and row holds at least one vertex in all kinds, so this is exact. The towel's
    interior vertices are off the grid (tasks.cloth): its 15 boundary nodes per side are on it.
    """
    if mesh.kind == "square":
        return float(np.ptp(mesh.vertices[:, 0]) / 14), float(np.ptp(mesh.vertices[:, 1]) / 14)
    spacings = []
    for axis in (0, 1):
        coords = mesh.vertices[:, axis]
        distinct = len(np.unique(np.round(coords, 9)))
        spacings.append(float(np.ptp(coords) / (distinct - 1)))
    return spacings[0], spacings[1]


def xy(mesh: ClothMesh, name: str) -> np.ndarray:
    return mesh.vertices[mesh.keypoints[name], :2]


def connected_components(n_vertices: int, edges: np.ndarray) -> int:
    parent = list(range(n_vertices))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a, b in edges:
        parent[root(int(a))] = root(int(b))
    return len({root(i) for i in range(n_vertices)})


@pytest.mark.parametrize("kind", CLOTH_KINDS)
def test_mesh_is_a_valid_flat_single_piece(kind: str) -> None:
    for mesh in meshes(kind):
        v, f = mesh.vertices, mesh.triangles
        assert mesh.kind == kind
        assert v.dtype == np.float64 and v.ndim == 2 and v.shape[1] == 3
        assert f.dtype == np.int32 and f.ndim == 2 and f.shape[1] == 3
        assert f.min() >= 0 and f.max() < len(v)
        assert np.all(v[:, 2] == 0.0)
        np.testing.assert_allclose(v[:, :2].mean(axis=0), 0.0, atol=1e-12)
        a, b, c = v[f[:, 0], :2], v[f[:, 1], :2], v[f[:, 2], :2]
        signed_area = 0.5 * ((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
        assert np.all(signed_area > 0.0), "triangles must be counter-clockwise seen from +z"
        assert np.array_equal(np.unique(f), np.arange(len(v))), "every vertex must be used"
        edges = mesh.edges()
        assert edges.dtype == np.int32 and edges.shape[1] == 2
        assert np.all(edges[:, 0] < edges[:, 1])
        assert len(np.unique(edges, axis=0)) == len(edges)
        assert connected_components(len(v), edges) == 1
        hx, hy = grid_spacings(mesh)
        assert mesh.spacing == pytest.approx(hx)
        lengths = mesh.rest_lengths()
        assert lengths.shape == (len(edges),)
        if kind == "square":   # irregular: no sliver edges, none much longer than a cell diagonal
            assert lengths.min() >= 0.3 * hx and lengths.max() <= 2.0 * hx
        else:
            assert lengths.min() >= min(hx, hy) - EPS and lengths.max() <= np.hypot(hx, hy) + EPS


@pytest.mark.parametrize("kind", ("tshirt", "trousers"))
def test_garment_cells_are_square(kind: str) -> None:
    for mesh in meshes(kind):
        hx, hy = grid_spacings(mesh)
        assert hy == pytest.approx(hx)
        lengths = mesh.rest_lengths()
        assert lengths.min() >= mesh.spacing - EPS and lengths.max() <= mesh.spacing * np.sqrt(2) + EPS


def test_rectangle_spacing_nearly_isotropic_and_ratio_exact() -> None:
    for mesh in meshes("rectangle"):
        hx, hy = grid_spacings(mesh)
        assert abs(hy / hx - 1.0) < 0.10
        width, height = np.ptp(mesh.vertices[:, 0]), np.ptp(mesh.vertices[:, 1])
        assert 0.30 - EPS <= width <= 0.32 + EPS
        assert 0.7 <= height / width <= 0.9
        assert len(np.unique(np.round(mesh.vertices[:, 0], 9))) == 15


def test_towel_keeps_its_diagonals_straight_and_nothing_else_on_the_grid() -> None:
    # tasks.cloth: straight lines of edges are where a crease snaps to, so only the triangle fold's
    # creases (the diagonals) and the boundary may be straight.
    mesh = square_cloth()
    h, n = mesh.spacing, 15
    corner = mesh.vertices[:, :2].min(axis=0)
    node = np.round((mesh.vertices[:, :2] - corner) / h)
    off_grid = np.linalg.norm((mesh.vertices[:, :2] - corner) / h - node, axis=1) > 0.02
    rows, cols = np.divmod(np.arange(n * n), n)
    on_lines = (rows == cols) | (rows + cols == n - 1) | (rows % (n - 1) == 0) | (cols % (n - 1) == 0)
    assert not off_grid[on_lines].any() and off_grid[~on_lines].mean() > 0.9
    edges = {tuple(e) for e in mesh.edges().tolist()}
    for k in range(n - 1):
        assert (k * n + k, (k + 1) * n + k + 1) in edges                      # bottom-left -> top-right
        assert (k * n + n - 1 - k, (k + 1) * n + n - 2 - k) in edges           # bottom-right -> top-left
    assert mesh.bending_scale == 0.25 and mesh.young_scale == 0.5
    np.testing.assert_array_equal(mesh.vertices, square_cloth().vertices)    # one fixed pattern


def test_towel_mesh_is_the_same_after_a_quarter_turn_but_not_mirrored() -> None:
    # tasks.cloth._symmetric_offsets: every corner lies in the same mesh, so a corner fold creases the
    # same way whichever corner it is; no mirror symmetry about a diagonal, which would lay the triangle
    # fold's flap vertex over vertex on the layer beneath.
    from scipy.spatial import cKDTree

    mesh = square_cloth()
    xy = mesh.vertices[:, :2]
    triangles = {frozenset(t) for t in mesh.triangles.tolist()}
    tree = cKDTree(xy)
    distance, image = tree.query(xy @ np.array([[0, -1], [1, 0]]).T)
    assert distance.max() < 1e-12
    assert {frozenset(image[list(t)].tolist()) for t in triangles} == triangles
    for mirror in ([[0, 1], [1, 0]], [[0, -1], [-1, 0]]):   # the two diagonals
        distance, _ = tree.query(xy @ np.array(mirror).T)
        assert np.median(distance) > 0.05 * mesh.spacing


def test_outline_vertices_are_the_boundary_of_the_cut_grid() -> None:
    mesh = square_cloth()
    rows, cols = np.divmod(np.arange(225), 15)
    assert mesh.outline_vertices() == frozenset(np.flatnonzero((rows % 14 == 0) | (cols % 14 == 0)).tolist())
    for tshirt in meshes("tshirt"):
        outline = tshirt.outline_vertices()
        assert tshirt.keypoints["left_sleeve_tip"] in outline and tshirt.keypoints["bottom_left"] in outline
        assert tshirt.keypoints["left_sleeve_target"] not in outline   # on the body, where no edge is


def test_default_towel_matches_reference_settings() -> None:
    mesh = square_cloth()
    assert len(mesh.vertices) == 225 and len(mesh.triangles) == 2 * 14 * 14
    assert np.ptp(mesh.vertices[:, 0]) == pytest.approx(0.30)
    assert mesh.spacing == pytest.approx(0.30 / 14)


@pytest.mark.parametrize("kind", CLOTH_KINDS)
def test_picked_corners_are_held_by_two_triangles(kind: str) -> None:
    # A corner vertex in a single triangle flips over and overstretches when the oracle picks it.
    for mesh in meshes(kind):
        for name, vertex in mesh.keypoints.items():
            assert np.count_nonzero((mesh.triangles == vertex).any(axis=1)) >= 2, (kind, name)


@pytest.mark.parametrize("kind", CLOTH_KINDS)
def test_keypoints_exist_and_are_distinct(kind: str) -> None:
    for mesh in meshes(kind):
        assert set(mesh.keypoints) == set(EXPECTED_KEYPOINTS[kind])
        indices = list(mesh.keypoints.values())
        assert all(isinstance(i, int) and 0 <= i < len(mesh.vertices) for i in indices)
        assert len(set(indices)) == len(indices)


@pytest.mark.parametrize("kind", ("square", "rectangle"))
def test_towel_keypoints_form_the_3x3_grid(kind: str) -> None:
    for mesh in meshes(kind):
        x, y = mesh.vertices[:, 0], mesh.vertices[:, 1]
        hx, hy = grid_spacings(mesh)
        x_at = {"left": x.min(), "right": x.max()}
        y_at = {"top": y.max(), "bottom": y.min()}
        for name in TOWEL_KEYPOINTS:
            px, py = xy(mesh, name)
            parts = name.split("_")
            x_part = next((p for p in parts if p in x_at), None)
            y_part = next((p for p in parts if p in y_at), None)
            if x_part:
                assert px == pytest.approx(x_at[x_part])
            else:
                assert abs(px) <= hx / 2 + EPS, name  # middle column: nearest the centre line
            if y_part:
                assert py == pytest.approx(y_at[y_part])
            else:
                assert abs(py) <= hy / 2 + EPS, name


def test_tshirt_keypoints_sit_where_named() -> None:
    for mesh in meshes("tshirt"):
        x, y, h = mesh.vertices[:, 0], mesh.vertices[:, 1], mesh.spacing
        tip_l, tip_r = xy(mesh, "left_sleeve_tip"), xy(mesh, "right_sleeve_tip")
        hem_l, hem_r = xy(mesh, "bottom_left"), xy(mesh, "bottom_right")
        sh_l, sh_r = xy(mesh, "left_shoulder"), xy(mesh, "right_shoulder")
        tgt_l, tgt_r = xy(mesh, "left_sleeve_target"), xy(mesh, "right_sleeve_target")
        collar = xy(mesh, "collar")
        assert tip_l[0] == pytest.approx(x.min()) and tip_r[0] == pytest.approx(x.max())
        assert hem_l[1] == pytest.approx(y.min()) and hem_r[1] == pytest.approx(y.min())
        assert sh_l[1] == pytest.approx(y.max()) and sh_r[1] == pytest.approx(y.max())
        # Hem corners straight below the shoulders: the hem-to-shoulder fold is a vertical one.
        assert hem_l[0] == pytest.approx(sh_l[0]) and hem_r[0] == pytest.approx(sh_r[0])
        assert tip_l[0] < hem_l[0] < tgt_l[0] < collar[0] < tgt_r[0] < hem_r[0] < tip_r[0]
        assert hem_l[1] < tip_l[1] < sh_l[1]
        # Target: the tip mirrored across the side seam, at the tip's height.
        assert tgt_l[0] == pytest.approx(2 * hem_l[0] - tip_l[0])
        assert tgt_l[1] == pytest.approx(tip_l[1])
        assert abs(collar[0]) < EPS and y.max() - h - EPS <= collar[1] < y.max()
        # No vertex under a sleeve: the sleeves stick out from the body only above the armpit.
        assert not np.any(((x < hem_l[0] - EPS) | (x > hem_r[0] + EPS)) & (y < tip_l[1] - EPS))
        # Left-right symmetric outline.
        for left, right in ((tip_l, tip_r), (hem_l, hem_r), (sh_l, sh_r), (tgt_l, tgt_r)):
            np.testing.assert_allclose(left, [-right[0], right[1]], atol=1e-12)
        assert 0.38 <= np.ptp(x) <= 0.53


def test_trousers_keypoints_sit_where_named() -> None:
    for mesh in meshes("trousers"):
        x, y = mesh.vertices[:, 0], mesh.vertices[:, 1]
        wl, wr, wc = xy(mesh, "waist_left"), xy(mesh, "waist_right"), xy(mesh, "waist_centre")
        lo, li = xy(mesh, "left_hem_outer"), xy(mesh, "left_hem_inner")
        ro, ri = xy(mesh, "right_hem_outer"), xy(mesh, "right_hem_inner")
        crotch = xy(mesh, "crotch")
        assert wl[0] == pytest.approx(x.min()) and wr[0] == pytest.approx(x.max())
        assert wl[1] == wr[1] == wc[1] == pytest.approx(y.max())
        assert lo[1] == li[1] == ri[1] == ro[1] == pytest.approx(y.min())
        assert lo[0] == pytest.approx(x.min()) and ro[0] == pytest.approx(x.max())
        assert lo[0] < li[0] < crotch[0] < ri[0] < ro[0]
        assert abs(wc[0]) < EPS and abs(crotch[0]) < EPS and y.min() < crotch[1] < y.max()
        # The gap between the legs is empty up to the crotch.
        assert not np.any((x > li[0] + EPS) & (x < ri[0] - EPS) & (y < crotch[1] - EPS))
        np.testing.assert_allclose(lo, [-ro[0], ro[1]], atol=1e-12)
        np.testing.assert_allclose(li, [-ri[0], ri[1]], atol=1e-12)
        assert 0.38 <= np.ptp(y) <= 0.52 and 0.26 <= np.ptp(x) <= 0.37


@pytest.mark.parametrize("kind", CLOTH_KINDS)
def test_vertex_counts_and_spacing_bounded(kind: str) -> None:
    low, high = VERTEX_RANGES[kind]
    for mesh in meshes(kind):
        assert low <= len(mesh.vertices) <= high
        assert 0.018 <= mesh.spacing <= 0.028


@pytest.mark.parametrize("kind", CLOTH_KINDS)
def test_same_seed_gives_identical_mesh(kind: str) -> None:
    a = make_cloth(kind, np.random.default_rng(7))
    b = make_cloth(kind, np.random.default_rng(7))
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.triangles, b.triangles)
    assert a.keypoints == b.keypoints and a.spacing == b.spacing


@pytest.mark.parametrize("kind", CLOTH_KINDS)
def test_different_seeds_give_different_instances(kind: str) -> None:
    sizes = {(np.ptp(m.vertices[:, 0]).round(6), np.ptp(m.vertices[:, 1]).round(6)) for m in meshes(kind)}
    assert len(sizes) >= len(SEEDS) // 2
    if kind != "square":  # the square only changes size; the others change shape
        aspects = {round(w / h, 6) for w, h in sizes}
        assert len(aspects) >= 3


def test_transformed_rotates_and_shifts_rigidly() -> None:
    mesh = make_cloth("tshirt", np.random.default_rng(3))
    moved = mesh.transformed(np.deg2rad(35.0), (0.05, -0.02))
    np.testing.assert_allclose(moved.rest_lengths(), mesh.rest_lengths(), rtol=0, atol=1e-12)
    assert moved.keypoints == mesh.keypoints and np.array_equal(moved.triangles, mesh.triangles)
    np.testing.assert_allclose(moved.vertices[:, :2].mean(axis=0), [0.05, -0.02], atol=1e-12)
    assert np.all(moved.vertices[:, 2] == 0.0)
    # +x of the cloth now points along the rotated direction.
    direction = xy(moved, "right_sleeve_tip") - xy(moved, "left_sleeve_tip")
    assert np.arctan2(direction[1], direction[0]) == pytest.approx(np.deg2rad(35.0))
    np.testing.assert_array_equal(mesh.vertices, make_cloth("tshirt", np.random.default_rng(3)).vertices)


def test_mesh_arrays_are_read_only() -> None:
    mesh = square_cloth()
    with pytest.raises(ValueError):
        mesh.vertices[0, 0] = 1.0


def test_unknown_kind_lists_the_known_kinds() -> None:
    with pytest.raises(ValueError) as info:
        make_cloth("scarf", np.random.default_rng(0))
    assert "scarf" in str(info.value)
    assert all(kind in str(info.value) for kind in CLOTH_KINDS)
