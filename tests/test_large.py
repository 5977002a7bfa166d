"""Large-mesh fast paths (issue 7) give the results of the plain computations they replace.

Each fast path is checked against a direct, slow formulation of the same quantity on small or
deliberately messy inputs (degenerate and duplicated faces, non-manifold edges, ties): streamed
and block-wise pooling, the rigid fits and their reuse, the OBJ frame reader that skips the
reference's face text, the stored-``.npz`` reader, and the coarse-to-fine pipeline on a
subdivided animation. No timings are asserted (``scripts/bench`` measures those).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

import nearrigid
from nearrigid import validate as _validate
from nearrigid.constants import GEOD_FLOOR_RTOL
from nearrigid.paper import dual_graph as DG
from nearrigid.paper.gradients import reference_frames_inverse
from nearrigid.unit_frame import unit_frame
from pipeline.animation import Animation
from pipeline.errors import InputError
from pipeline.io.readers import read_animation, read_mesh
from pipeline.io.writers import write_animation

DEFAULT = Path(__file__).resolve().parents[1] / "data" / "default.npz"


def messy(anim):
    """An animation's frames and faces plus the defects large real meshes have.

    Adds a collapsed face (repeated vertex), a zero-area sliver, a face duplicated in reverse
    orientation (a non-manifold edge and a double cover) and a third face on an existing edge,
    plus an unreferenced vertex.
    """
    X, F = np.asarray(anim.frames), np.asarray(anim.faces)
    n = X.shape[1]
    mid = 0.5 * (X[:, F[0, 0]] + X[:, F[0, 1]])  # on edge (F[0,0], F[0,1]): a sliver
    far = X[:, F[5, 2]] + 0.01
    X = np.concatenate([X, mid[:, None], far[:, None], X[:, :1] + 100.0], axis=1)
    extra = np.array([
        [F[3, 0], F[3, 0], F[3, 1]],   # collapsed
        [F[0, 0], F[0, 1], n],         # zero area: n lies on the edge
        F[7, ::-1],                    # double cover
        [F[5, 0], F[5, 1], n + 1],     # third face on edge (F[5,0], F[5,1])
    ])
    return np.ascontiguousarray(X), np.concatenate([F, extra]).astype(np.int64)


# --------------------------------------------------------------------------------------------
# Pooling: streamed, block-wise, equal to the in-memory computation
# --------------------------------------------------------------------------------------------

def in_memory_pooling(X, F, coarse, cof):
    """Everything at once: (T, m, 3, 3) gradients, then the max over frames and the pooled means."""
    fine = nearrigid.dual_graph(X[0], F)
    M = np.stack(list(DG.face_gradients(X, F, fine)))  # (T, m, 3, 3), donors applied
    D = np.zeros(fine.n_edges)
    for t in range(1, len(M)):  # the plain whole-array form of Eq. 4's numerator
        diff = M[t][fine.pairs[:, 0]] - M[t][fine.pairs[:, 1]]
        np.maximum(D, np.einsum("eab,eab->e", diff, diff), out=D)
    S = sp.csr_matrix((fine.face_area, (cof, np.arange(len(F)))), shape=(coarse.n_faces, len(F)))
    w = np.asarray(S.sum(axis=1)).ravel()
    w[w <= 0] = 1.0
    pooled = np.stack([(S @ m.reshape(len(F), 9)).reshape(-1, 3, 3) / w[:, None, None] for m in M])
    return fine, DG.finish_deformation_distance(D, fine), pooled


@pytest.mark.parametrize("chunk", [None, 1, 7, 1000])
def test_streamed_pooling_equals_the_in_memory_computation(chain, chunk):
    X, F = messy(chain)
    _, degenerate = reference_frames_inverse(X[0], F)
    assert degenerate.sum() >= 2  # the donor path is exercised
    # Coarse "mesh": pairs of consecutive faces merged, as a nearest-face map would.
    cof = np.arange(len(F)) // 2
    coarse = nearrigid.dual_graph(X[0], F[::2])
    fine, D_ref, pooled_ref = in_memory_pooling(X, F, coarse, cof)
    got = nearrigid.pool_deformation(X, F, coarse, cof, chunk=chunk)
    np.testing.assert_array_equal(got.fine_graph.pairs, fine.pairs)
    # Bit for bit: the blocks do the same arithmetic per face and per edge.
    np.testing.assert_allclose(got.fine_D, D_ref, rtol=0, atol=0)
    np.testing.assert_allclose(got.coarse_gradients, pooled_ref, rtol=0, atol=0)
    np.testing.assert_allclose(got.fine_D, nearrigid.deformation_distance(X, F, fine), rtol=0, atol=0)


def test_pooling_reads_a_lazy_frame_sequence_once_per_frame(chain):
    X, F = messy(chain)
    coarse = nearrigid.dual_graph(X[0], F)
    cof = np.arange(len(F))

    class Frames:
        """A sequence that hands out one frame at a time and counts the accesses."""

        def __init__(self):
            self.loads = 0

        def __len__(self):
            return len(X)

        def __getitem__(self, t):
            if not -len(X) <= t < len(X):
                raise IndexError(t)
            self.loads += 1
            return X[t].copy()

    frames = Frames()
    progress = []
    got = nearrigid.pool_deformation(frames, F, coarse, cof, progress=lambda i, n: progress.append((i, n)))
    ref = nearrigid.pool_deformation(X, F, coarse, cof)
    assert frames.loads == len(X) + 1  # frames[0] for the reference, then one pass
    assert progress[-1] == (len(X), len(X)) and len(progress) == len(X)
    np.testing.assert_allclose(got.fine_D, ref.fine_D, rtol=0, atol=0)
    np.testing.assert_allclose(got.coarse_D, ref.coarse_D, rtol=0, atol=0)


def test_given_fine_graph_is_used_as_is(chain):
    X, F = chain.frames, chain.faces
    g = nearrigid.dual_graph(X[0], F)
    got = nearrigid.pool_deformation(X, F, g, np.arange(len(F)), fine_graph=g)
    assert got.fine_graph is g


# --------------------------------------------------------------------------------------------
# Dual graph: guard for a faster construction on 1M-face meshes
# --------------------------------------------------------------------------------------------

def brute_force_pairs(F):
    """Every pair of faces sharing an edge, and the edges each pair shares (dict over edges)."""
    faces_of_edge = {}
    for f, tri in enumerate(F.tolist()):
        for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
            if a != b:
                faces_of_edge.setdefault((min(a, b), max(a, b)), []).append(f)
    shared = {}
    for edge, fs in faces_of_edge.items():
        for i in fs:
            for j in fs:
                if i < j:
                    shared.setdefault((i, j), set()).add(edge)
    return shared


def test_dual_graph_matches_a_brute_force_oracle_on_a_messy_mesh(quadruped):
    X, F = messy(quadruped)
    F = np.concatenate([F, F[10:20]])  # exact duplicates: each pair appears twice over
    g = nearrigid.dual_graph(X[0], F)
    shared = brute_force_pairs(F)
    expected = np.array(sorted(shared), dtype=np.int64)
    np.testing.assert_array_equal(g.pairs, expected)
    for (i, j), (a, b) in zip(g.pairs.tolist(), g.edge_vertices.tolist()):
        assert (a, b) in shared[(i, j)]
    c = X[0][F].mean(axis=1)
    geod = np.linalg.norm(c[expected[:, 0]] - c[expected[:, 1]], axis=1)
    np.testing.assert_allclose(g.geod, np.maximum(geod, GEOD_FLOOR_RTOL * geod.mean()), rtol=1e-12)


# --------------------------------------------------------------------------------------------
# Rigid fits: vertex parts, Kabsch through the sparse outer products, reuse in rigidity_error
# --------------------------------------------------------------------------------------------

def outer_product_fits(X, vp, K):
    """Kabsch with H from an explicit (n, 9) table of outer products, frame by frame."""
    T, n, _ = X.shape
    use = vp >= 0
    S = sp.csr_matrix((np.ones(int(use.sum())), (vp[use], np.flatnonzero(use))), shape=(K, n))
    count = np.maximum(np.asarray(S.sum(axis=1)).ravel(), 1.0)
    P = X[0]
    cP = (S @ P) / count[:, None]
    R, tr = np.empty((K, T, 3, 3)), np.empty((K, T, 3))
    for t in range(T):
        Q = X[t]
        cQ = (S @ Q) / count[:, None]
        H = (S @ (P[:, :, None] * Q[:, None, :]).reshape(n, 9)).reshape(K, 3, 3)
        H -= count[:, None, None] * cP[:, :, None] * cQ[:, None, :]
        U, _, Vt = np.linalg.svd(H)
        d = np.sign(np.linalg.det(np.swapaxes(Vt, 1, 2) @ np.swapaxes(U, 1, 2)))
        d[d == 0] = 1.0
        Dm = np.ones((K, 3))
        Dm[:, 2] = d
        R[:, t] = np.swapaxes(Vt, 1, 2) @ (Dm[:, :, None] * np.swapaxes(U, 1, 2))
        tr[:, t] = cQ - np.einsum("kab,kb->ka", R[:, t], cP)
    return R, tr


def test_rigid_fits_and_error_match_the_direct_formulas(quadruped):
    X, F = messy(quadruped)
    labels = _validate.compact_labels(np.concatenate([quadruped.face_parts, [0, 1, 2, 3]]))
    K = int(labels.max()) + 1
    vp = nearrigid.vertex_labels(X[0], F, labels)
    assert (vp < 0).sum() == 1  # the unreferenced vertex
    R, tr = nearrigid.fit_rigid_motions(X, vp, K)
    # The fits run in the reference's unit frame (any coordinate scale); the direct formula is
    # evaluated in the same frame so that both see the same numbers.
    frame = unit_frame(X[0])
    R_ref, t_ref = outer_product_fits(frame.to_unit(X), vp, K)
    t_ref = frame.translations_from_unit(R_ref, t_ref)
    # The fits centre every frame at its vertex mean before the products (the refinement's
    # moment residuals need that) and run frames in blocks: other rounding than the direct
    # formula's, up to 2e-10 here; both are least-squares optima, so their residuals agree.
    np.testing.assert_allclose(R, R_ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(tr, t_ref, rtol=0, atol=1e-9)
    use = np.flatnonzero(vp >= 0)

    def residual(RR, tt):
        pred = np.einsum("vtab,vb->tva", RR[vp[use]], X[0, use]) + np.swapaxes(tt[vp[use]], 0, 1)
        return ((X[:, use] - pred) ** 2).sum()

    np.testing.assert_allclose(residual(R, tr), residual(R_ref, t_ref), rtol=1e-12)

    err = nearrigid.rigidity_error(X, F, labels)
    reused = nearrigid.rigidity_error(X, F, labels, vertex_part=vp, motions=(R, tr))
    assert reused.overall == err.overall
    np.testing.assert_allclose(reused.per_part, err.per_part, rtol=0, atol=0)
    # Direct: every vertex predicted by its part's motion, every frame.
    use = np.flatnonzero(vp >= 0)
    pred = np.einsum("vtab,vb->tva", R[vp[use]], X[0, use]) + np.swapaxes(tr[vp[use]], 0, 1)
    sq = ((X[:, use] - pred) ** 2).sum(axis=2).sum(axis=0)
    diag = np.linalg.norm(X[0].max(axis=0) - X[0].min(axis=0))
    np.testing.assert_allclose(err.overall, 1000 * np.sqrt(sq.sum() / (3 * len(use) * len(X))) / diag, rtol=1e-12)
    per = np.bincount(vp[use], weights=sq, minlength=K) / (3 * np.bincount(vp[use], minlength=K) * len(X))
    # Rigid parts' errors are round-off (~4e-11): the unit frame's round-off differs from the
    # direct formula's by ~1e-15, hence the absolute floor.
    np.testing.assert_allclose(err.per_part, 1000 * np.sqrt(per) / diag, rtol=1e-12, atol=1e-13)


def test_rigidity_error_refuses_reuse_with_labels_it_would_renumber(quadruped):
    X, F = quadruped.frames, quadruped.faces
    labels = quadruped.face_parts.max() - quadruped.face_parts  # valid, but not in first-appearance order
    assert not np.array_equal(_validate.compact_labels(labels), labels)
    vp = nearrigid.vertex_labels(X[0], F, labels)
    with pytest.raises(nearrigid.InputError, match="first appearance"):
        nearrigid.rigidity_error(X, F, labels, vertex_part=vp)
    with pytest.raises(nearrigid.InputError, match="vertex_part"):
        nearrigid.rigidity_error(X, F, _validate.compact_labels(labels), vertex_part=vp[:-1])


# --------------------------------------------------------------------------------------------
# Coarse mesh: closest-face ties resolved through 1-D edge keys
# --------------------------------------------------------------------------------------------

def test_canonical_ties_pick_the_lowest_face_around_a_vertex_or_edge(quadruped):
    from pipeline.coarse import _canonical_ties

    V, F = quadruped.frames[0], quadruped.faces
    m = len(F)
    rng = np.random.default_rng(3)
    idx = rng.integers(0, m, size=300)
    bary = np.zeros((300, 3))
    corner = rng.integers(0, 3, size=300)
    bary[np.arange(100), corner[:100]] = 1.0                  # on a vertex
    bary[100:200] = 0.5
    bary[np.arange(100, 200), corner[100:200]] = 0.0          # on the edge opposite `corner`
    bary[200:] = rng.dirichlet([1, 1, 1], size=100)           # inside
    got = _canonical_ties(F, idx, bary, len(V))
    for q in range(300):
        tri = F[idx[q]]
        if q < 100:
            expect = min(f for f in range(m) if tri[corner[q]] in F[f])
        elif q < 200:
            edge = set(np.delete(tri, corner[q]).tolist())
            expect = min(f for f in range(m) if edge <= set(F[f].tolist()))
        else:
            expect = idx[q]
        assert got[q] == expect, q


# --------------------------------------------------------------------------------------------
# Readers: OBJ frames sharing the reference's face text, stored .npz members
# --------------------------------------------------------------------------------------------

@pytest.fixture()
def obj_folder(tmp_path, quadruped):
    X, F = quadruped.frames[:5], quadruped.faces
    names = ["rest"] + [f"{t:04d}" for t in range(1, len(X))]
    write_animation(tmp_path / "anim", X, F, names=names, fmt="obj")
    return tmp_path / "anim", X, F


def count_full_parses(monkeypatch):
    import pipeline.io.mesh_formats as mesh_formats

    calls = []
    full = mesh_formats._parse_obj_with_tail

    def counted(path, data):
        calls.append(Path(path).name)
        return full(path, data)

    monkeypatch.setattr(mesh_formats, "_parse_obj_with_tail", counted)
    return calls


@pytest.mark.parametrize("ref_line_end, frame_line_end", [("\n", "\n"), ("\r\n", "\n"), ("\n", "\r\n")])
def test_obj_frames_with_the_reference_faces_parse_only_vertices(obj_folder, monkeypatch, ref_line_end, frame_line_end):
    folder, X, F = obj_folder
    for p in folder.glob("*.obj"):
        end = ref_line_end if p.stem == "rest" else frame_line_end
        p.write_bytes(p.read_bytes().replace(b"\n", end.encode()))
    calls = count_full_parses(monkeypatch)
    anim = read_animation(folder)
    assert calls == ["rest.obj"]  # frames took the fast path
    np.testing.assert_allclose(anim.frames, X, rtol=0, atol=0)
    np.testing.assert_array_equal(anim.faces, F)
    for t, name in enumerate(anim.frame_names):
        V, Ft = read_mesh(folder / f"{name}.obj")
        np.testing.assert_allclose(anim.frames[t], V, rtol=0, atol=0)
        np.testing.assert_array_equal(Ft, F)


def test_obj_frame_fast_path_falls_back_and_reports_like_a_full_parse(obj_folder, monkeypatch):
    folder, X, F = obj_folder
    frame = folder / "0002.obj"
    text = frame.read_text()
    # Face text differs (one face renumbered): the full parse runs and names the face.
    lines = text.splitlines(keepends=True)
    k = next(i for i, line in enumerate(lines) if line.startswith("f "))
    a, b, c = (int(w) for w in lines[k + 3].split()[1:])
    frame.write_text("".join(lines[:k + 3] + [f"f {b} {a} {c}\n"] + lines[k + 4:]))
    calls = count_full_parses(monkeypatch)
    with pytest.raises(InputError, match=r"0002\.obj.*face 3 is"):
        read_animation(folder)
    assert "0002.obj" in calls
    # An extra face among the vertices: the same tail, but more faces than the reference.
    frame.write_text(text.replace("v ", f"f {a} {b} {c}\nv ", 1))
    with pytest.raises(InputError, match=r"0002\.obj.*faces, but the reference"):
        read_animation(folder)
    # A vertex fewer with the same faces: not taken as the reference's mesh (the full parse
    # finds the face that now points past the last vertex).
    first_v = text.index("v ")
    frame.write_text(text[:first_v] + text[text.index("\n", first_v) + 1:])
    n = len(X[0])
    with pytest.raises(InputError, match=rf"0002\.obj: line \d+: a face references vertex {n} but the file has {n - 1}"):
        read_animation(folder)
    # A bad number on the fast path: same message and line as a full parse.
    frame.write_text(text.replace("v ", "v nope ", 1))
    with pytest.raises(InputError, match=r"0002\.obj: line 1: expected a number in a vertex line, got 'nope'"):
        read_animation(folder)


def test_obj_relative_indices_and_vertices_after_faces(tmp_path):
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
    rel = "".join(f"v {x} {y} {z}\n" for x, y, z in V) + "f -4 -3 -2\nf -4 -2 -1\n"
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "rest.obj").write_text(rel)
    (tmp_path / "a" / "0001.obj").write_text(rel.replace("v 0.0 0.0 1.0", "v 0.0 0.0 2.0"))
    anim = read_animation(tmp_path / "a")
    np.testing.assert_array_equal(anim.faces, [[0, 1, 2], [0, 2, 3]])
    np.testing.assert_allclose(anim.frames[1, 3], [0, 0, 2], rtol=0, atol=0)
    # Vertices after the first face: no face tail is kept, every frame is parsed in full.
    inter = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nv {z} 0 1\nf 1 3 4\n"
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "rest.obj").write_text(inter.format(z=0))
    (tmp_path / "b" / "0001.obj").write_text(inter.format(z=5))
    anim = read_animation(tmp_path / "b")
    np.testing.assert_allclose(anim.frames[:, 3, 0], [0, 5], rtol=0, atol=0)


@pytest.mark.parametrize("save", [np.savez, np.savez_compressed])
def test_npz_fast_path_reads_what_np_load_reads(tmp_path, quadruped, save):
    X = np.asarray(quadruped.frames)
    path = tmp_path / "anim.npz"
    save(path, faces=quadruped.faces, frames=X, frame_names=np.array([f"f{t}" for t in range(len(X))]))
    anim = read_animation(path)
    np.testing.assert_allclose(anim.frames, X, rtol=0, atol=0)
    assert anim.frames.flags.c_contiguous and anim.frames.flags.writeable
    np.testing.assert_array_equal(anim.faces, quadruped.faces)
    assert anim.frame_names[1] == "f1"


def test_npz_fast_path_refuses_a_cut_off_member(tmp_path, quadruped):
    path = tmp_path / "anim.npz"
    np.savez(path, frames=np.asarray(quadruped.frames), faces=quadruped.faces)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="anim.npz"):
        read_animation(path)


# --------------------------------------------------------------------------------------------
# The pipeline on a subdivided animation finds the parent's parts
# --------------------------------------------------------------------------------------------

def test_subdivided_animation_is_segmented_like_its_parent():
    from pipeline.run import segment_animation

    anim = read_animation(DEFAULT)
    X, F = anim.frames, anim.faces
    m, n = len(F), X.shape[1]
    # 1 -> 4 midpoint subdivision, the same for every frame; children of face i at rows 4i..4i+3.
    e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    keys, inv = np.unique(e[:, 0] * n + e[:, 1], return_inverse=True)
    mid = n + inv.reshape(3, m).T
    a, b, c = F.T
    ab, bc, ca = mid.T
    F4 = np.stack([np.stack(t, 1) for t in ([a, ab, ca], [ab, b, bc], [ca, bc, c], [ab, bc, ca])], axis=1).reshape(-1, 3)
    X4 = np.concatenate([X, 0.5 * (X[:, keys // n] + X[:, keys % n])], axis=1)
    parent = np.repeat(np.arange(m), 4)
    base = segment_animation(anim)
    fine = segment_animation(Animation(X4, F4))
    assert fine.n_parts == base.n_parts
    assert nearrigid.adjusted_rand_index(fine.labels, base.labels[parent]) >= 0.9
