"""α-expansion on the refinement's energy: the node graph of a band and the expansion sweeps.

Each move offers one label to the faces within reach of it and solves the binary choice (keep
the current label or take the offered one) by one s-t min cut (PyMaxflow). The offered label is
called ``label`` here; ``alpha`` elsewhere is the deformation weight of the boundary term.
"""

from __future__ import annotations

import numpy as np

from ..constants import REFINE_RTOL
from ..paper.clustering import merge_islands
from ..paper.dual_graph import DualGraph, graph_components


#: Skip offers whose outcome cannot have changed (False only to check that skipping changes nothing).
_OFFERS_REMEMBERED = True
#: A node's cost difference must exceed its edges' weight by this factor to be sure it keeps its
#: label however the sums of the cut's terms round (their error is a few ulps of those weights).
_BOUND_MARGIN = 1.0 + 1e-9


def row_entries(indptr, rows, count=None) -> np.ndarray:
    """Positions in a CSR ``indptr``'s entry arrays of every entry of ``rows``, row after row, each row's in order.

    ``count`` (``indptr[rows + 1] - indptr[rows]``), if the caller has it, is not formed again.
    """
    start = indptr[rows]
    if count is None:
        count = indptr[np.asarray(rows) + 1] - start
    ends = count.cumsum()
    return (start - ends + count).repeat(count) + np.arange(int(ends[-1]) if len(ends) else 0)


class NodeGraph:
    """The faces that may move, with every fixed same-label patch contracted to one node.

    Expansions and the connectivity rule then run on a graph of band size however large the mesh:
    a fixed patch is connected through itself, so a label stays connected iff it is on this graph.
    """

    def __init__(self, graph: DualGraph, labels, active, pair_weight):
        m = graph.n_faces
        act = np.flatnonzero(active)
        n_act = len(act)
        node = np.full(m, -1, dtype=np.int64)
        node[act] = np.arange(n_act)
        i, j = graph.pairs[:, 0], graph.pairs[:, 1]
        if n_act < m:
            fixed = ~active
            same = fixed[i] & fixed[j] & (labels[i] == labels[j])
            n_patch, patch = graph.components(same)
            used = np.unique(patch[fixed])
            remap = np.full(n_patch, -1, dtype=np.int64)
            remap[used] = n_act + np.arange(len(used))
            node[fixed] = remap[patch[fixed]]
        N = int(node.max()) + 1
        a, b = node[i], node[j]
        keep = a != b
        lo, hi = np.minimum(a[keep], b[keep]), np.maximum(a[keep], b[keep])
        key, inv = np.unique(lo * N + hi, return_inverse=True)
        self.pairs = np.stack([key // N, key % N], axis=1)
        self.weight = np.bincount(inv, weights=pair_weight[keep], minlength=len(key))
        length = np.bincount(inv, weights=graph.edge_length[keep], minlength=len(key))
        self.node, self.active_faces, self.n_active, self.n_nodes = node, act, n_act, N
        self.node_label = np.zeros(N, dtype=np.int64)
        self.node_label[node] = labels
        self.graph = DualGraph(
            pairs=self.pairs,
            edge_vertices=np.zeros((len(key), 2), dtype=np.int64),
            edge_length=length,
            geod=np.ones(len(key)),
            face_area=np.bincount(node, weights=graph.face_area, minlength=N),
            centroids=np.zeros((N, 3)),
        )
        # Node -> its dual edges (CSR), so that a move looks at the edges of the nodes it may switch only.
        ends = self.pairs.T.ravel()
        self.p, self.q = np.ascontiguousarray(self.pairs[:, 0]), np.ascontiguousarray(self.pairs[:, 1])
        # Per node: the weight of its edges, the most a switch can save on boundaries.
        self.node_weight = np.bincount(ends, weights=np.concatenate([self.weight, self.weight]), minlength=N)
        order = np.argsort(ends, kind="stable")
        self.edge_of = order % len(key)
        self.degree = np.bincount(ends, minlength=N)
        self.edge_start = np.concatenate([[0], np.cumsum(self.degree)])
        # Node -> its neighbours (the other ends of its edges, in the same CSR), for the candidates' search.
        self.neighbours = np.concatenate([self.q, self.p])[order]
        # Per CSR entry: its edge's weight and whether the row's node is the edge's first end. A
        # node's row lists the edges where it is first, then those where it is second, each in
        # edge order: per node, the sums of a move over either kind add in the order of the edges.
        self.row_weight, self.row_first = self.weight[self.edge_of], order < len(key)

    @property
    def adjacency(self):
        """``(N, N)`` sparse matrix with 1 on every edge of the node graph."""
        return self.graph.matrix(1.0)

    def edges_at(self, nodes) -> np.ndarray:
        """Sorted ids of the dual edges with an end in ``nodes``."""
        at = row_entries(self.edge_start, nodes)
        touched = np.zeros(len(self.pairs), dtype=bool)
        touched[self.edge_of[at]] = True
        return np.flatnonzero(touched)


def _candidates(ng: NodeGraph, labels, K: int, rings: int, stale=None, previous=None) -> list:
    """Per label ``k < K``: the nodes (sorted) within ``rings`` dual rings of ``k``'s nodes.

    One breadth-first search for all the labels at once, over ``(label, node)`` pairs: the work
    is the nodes each label reaches, not ``rings`` products over the whole graph, and a few
    array operations per ring rather than one graph search per label. With ``previous`` (this
    function's answer for an earlier labelling) only the labels marked in ``stale (K,) bool``,
    those whose nodes changed since, are searched again: the others' answers stand.
    """
    N = ng.n_nodes
    out = [None] * K if previous is None else list(previous)
    todo = np.arange(K) if previous is None else np.flatnonzero(stale)
    if todo.size == 0:
        return out
    # Row r of the search is label todo[r]; a pair (r, node) is the key r N + node.
    row = np.full(K, -1, dtype=np.int64)
    row[todo] = np.arange(len(todo))
    seed = np.flatnonzero(row[labels] >= 0)
    reached = np.zeros(len(todo) * N, dtype=bool)
    front = row[labels[seed]] * N + seed
    reached[front] = True
    new = np.empty_like(reached)
    for _ in range(rings):
        if front.size == 0:
            break
        node = front % N
        count = ng.degree[node]
        at = row_entries(ng.edge_start, node, count)
        # The pairs first reached in this ring, by a mark on the table rather than a sort of
        # the (repeating) neighbours: the same sorted front.
        new[:] = False
        new[(front - node).repeat(count) + ng.neighbours[at]] = True
        new &= ~reached
        front = np.flatnonzero(new)
        reached |= new
    # Every label's nodes from one flatnonzero of the table: its entries are row-major.
    hit = np.flatnonzero(reached)
    bounds = np.searchsorted(hit, np.arange(len(todo) + 1) * N)
    for r, k in enumerate(todo.tolist()):
        out[k] = hit[bounds[r]:bounds[r + 1]] - r * N
    return out


def _best_expansion(ng: NodeGraph, labels, cost, label: int, nodes):
    """Best expansion of ``label`` over ``labels`` restricted to ``nodes`` (sorted; active, may take ``label``, do not have it now).

    The move is submodular for the Potts term, so one s-t min cut solves it (Kolmogorov & Zabih
    2004): per edge ``A = w [L_p != L_q]``, ``B = C = w``, ``D = 0``.
    """
    K, n = cost.shape[1], len(nodes)
    flat = cost.reshape(-1)
    at_node = nodes * K
    own = labels[nodes]
    # A node's switch costs at least its cost difference less the weights of its edges (a
    # switch can save at most every boundary it sits on): if that is positive at every node,
    # nothing switches, and the cut is not built. (count_nonzero: np.all's overhead is more
    # than these arrays' work, and a search makes thousands of offers.)
    c = flat[at_node + label] - flat[at_node + own]
    if np.count_nonzero(c >= _BOUND_MARGIN * ng.node_weight[nodes]) == n:
        return nodes[:0]
    import maxflow

    local = np.full(ng.n_nodes, -1, dtype=np.int64)
    local[nodes] = np.arange(n)
    # Only the edges at a movable node enter the move's energy: each from the CSR rows of its
    # movable ends, its share added to that end (``row_first``: whether it is the edge's p).
    count = ng.degree[nodes]
    at = row_entries(ng.edge_start, nodes, count)
    end, other = np.arange(n).repeat(count), ng.neighbours[at]
    lo, w, first, Lo = local[other], ng.row_weight[at], ng.row_first[at], labels[other]
    differ = own.repeat(count) != Lo
    fixed = lo < 0
    # Every end's share in one bincount over (kind, end) slots, the kinds: other end fixed, seen
    # from p / from q; both ends movable, seen from p / from q. A slot sums its entries in their
    # order, as a bincount over that kind alone does, and the kinds are added to u in the same
    # order as one bincount each would be: the same bits, a quarter of the calls.
    # Other end fixed: the switch changes the edge from [L_end != L_o] to [label != L_o], a
    # share of w ((L_o != label) - differ).
    # Both ends movable, seen from p (first) and from q:
    # A + (C - A) x_p + (D - C) x_q + (B + C - A - D) (1 - x_p) x_q, shares w - A and -w
    # (A = w differ). Each share is w times -1, 0 or 1, exactly as the differences were.
    movable = ~fixed
    share = np.subtract((Lo != label) | movable, differ & (fixed | first), dtype=np.float64)
    share *= w
    slot = end + n * (2 * movable + ~first)
    kinds = np.bincount(slot, weights=share, minlength=4 * n).reshape(4, n)
    u = c
    u += kinds[0]
    u += kinds[1]
    u += kinds[2] - kinds[3]
    if np.count_nonzero(u >= 0) == n:
        # No node gains by switching alone and no edge to the sink: the cut keeps every node.
        return nodes[:0]
    # The cut's edges seen from their p, by increasing p (``nodes`` is sorted), each p's in edge
    # order: the order of the edges themselves, which are sorted by (p, q).
    bp = first & movable
    A = w[bp] * differ[bp]
    g = maxflow.Graph[float](n, len(A))
    ids = g.add_nodes(n)
    g.add_edges(ids[end[bp]], ids[lo[bp]], 2.0 * w[bp] - A, np.zeros(len(A)))
    g.add_grid_tedges(ids, np.maximum(u, 0.0), np.maximum(-u, 0.0))
    g.maxflow()
    take = g.get_grid_segments(ids)  # sink side: x = 1, switch to label
    return nodes[take]


def _among(labels, which) -> np.ndarray:
    """``np.isin(labels, which)`` for non-negative labels, by a lookup table (isin's sort costs more on these sizes)."""
    which = np.asarray(which)
    mark = np.zeros(max(int(labels.max(initial=-1)), int(which.max(initial=-1))) + 1, dtype=bool)
    mark[which] = True
    return mark[labels]


def _connected(ng: NodeGraph, labels, which) -> bool:
    """True if each of the labels ``which`` is one connected patch of the node graph."""
    sel = _among(labels, which)
    idx = np.flatnonzero(sel)
    loc = np.full(ng.n_nodes, -1, dtype=np.int64)
    loc[idx] = np.arange(len(idx))
    p, q = ng.pairs[:, 0], ng.pairs[:, 1]
    e = sel[p] & sel[q] & (labels[p] == labels[q])
    n_comp, _ = graph_components(len(idx), loc[p[e]], loc[q[e]])
    return n_comp == len(np.unique(labels[idx]))


def _merge_islands_of(ng: NodeGraph, labels, which) -> np.ndarray:
    """:func:`nearrigid.merge_islands` of the node graph where only the labels ``which`` can be in pieces.

    The other labels are connected, so each of their neighbours of ``which``'s nodes is
    contracted to one node per label: a piece joins the neighbour label with the longest shared
    edge there as on the whole graph (the lengths to a label add up either way), at the cost
    of the moved labels, not of the graph. Nodes keep their order, so ties break the same way.
    """
    sel = _among(labels, which)
    idx = np.flatnonzero(sel)
    p, q = ng.pairs[:, 0], ng.pairs[:, 1]
    e = sel[p] | sel[q]
    p, q, length = p[e], q[e], ng.graph.edge_length[e]
    ring = np.unique(np.concatenate([p[~sel[p]], q[~sel[q]]]))
    ring_label, ring_node = np.unique(labels[ring], return_inverse=True)
    loc = np.full(ng.n_nodes, -1, dtype=np.int64)
    loc[idx] = np.arange(len(idx))
    loc[ring] = len(idx) + ring_node
    n = len(idx) + len(ring_label)
    a, b = loc[p], loc[q]
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    key, inv = np.unique(lo * n + hi, return_inverse=True)
    area = ng.graph.face_area
    sub = DualGraph(
        pairs=np.stack([key // n, key % n], axis=1),
        edge_vertices=np.zeros((len(key), 2), dtype=np.int64),
        edge_length=np.bincount(inv, weights=length, minlength=len(key)),
        geod=np.ones(len(key)),
        face_area=np.concatenate([area[idx], np.bincount(ring_node, weights=area[ring], minlength=len(ring_label))]),
        centroids=np.zeros((n, 3)),
    )
    out = labels.copy()
    out[idx] = merge_islands(sub, np.concatenate([labels[idx], ring_label]))[:len(idx)]
    return out


def _node_energy(ng: NodeGraph, labels, cost) -> float:
    p, q = ng.pairs[:, 0], ng.pairs[:, 1]
    na = ng.n_active
    return float(cost[np.arange(na), labels[:na]].sum() + ng.weight[labels[p] != labels[q]].sum())


def _energy_change(ng: NodeGraph, old, new, cost, changed=None, e=None) -> float:
    """``_node_energy(new) - _node_energy(old)`` from the nodes that changed and their edges only.

    ``changed`` (``flatnonzero(old != new)``) and ``e`` (``ng.edges_at(changed)``), if given,
    are not found again: a kept move marks the same nodes and edges.
    """
    changed = np.flatnonzero(old != new) if changed is None else changed
    act = changed[changed < ng.n_active]
    d = cost[act, new[act]].sum() - cost[act, old[act]].sum()
    e = ng.edges_at(changed) if e is None else e
    p, q = ng.pairs[e, 0], ng.pairs[e, 1]
    cut = (new[p] != new[q]).astype(np.float64) - (old[p] != old[q])
    return float(d + ng.weight[e] @ cut)


def expansion(ng: NodeGraph, labels, cost, K: int, rings: int, max_sweeps: int, keep_all: bool, memo: dict | None = None):
    """α-expansion sweeps over all labels on the node graph; a move is kept if, made connected, it lowers the energy.

    Parameters
    ----------
    ng : NodeGraph
    labels : (N,) int64
        Label of every node (``ng.node_label`` at the start), ``0..K-1``.
    cost : (n_active, K) float64
        Data cost of every active node under every label.
    K : int
    rings : int
        A node may take the labels within this many dual rings of it (per sweep).
    max_sweeps : int
    keep_all : bool
        Refuse a move that would leave a label without nodes.
    memo : dict, optional
        Carried from one call to the next on the same ``ng``, ``K`` and ``rings`` (e.g. the rounds
        of :func:`nearrigid.refine`): the candidates of the last sweep and the labelling they are
        for, so that a later call searches again only the labels whose nodes changed since.

    Returns
    -------
    labels : (N,) int64
    moves : int
        Accepted moves.

    Notes
    -----
    Labels are offered largest part first; a move's islands are merged into neighbours
    (:func:`nearrigid.merge_islands`) before its energy change is measured, fixed nodes never
    change, and a move is kept only if ``E`` falls by more than ``REFINE_RTOL`` of it, so ``E``
    never rises and the sweeps end. The input is not modified.
    """
    current = _node_energy(ng, labels, cost)
    moves = 0
    # Islands are merged near the moved labels only when every other label is one patch.
    n_pieces, _ = ng.graph.label_components(labels)
    whole = n_pieces == np.count_nonzero(np.bincount(labels))
    cand, stale = None, None
    # A label's offer is made again only if its outcome may differ: the cut reads the labels of
    # its candidate nodes and of their neighbours only, so an offer that flipped nothing stands
    # while no accepted move changed a node within one ring of the candidates (``touched``: the
    # last move, counted in ``moves``, that did), and any offer stands while no move is accepted.
    touched = np.zeros(ng.n_nodes, dtype=np.int64)
    offered: dict = {}  # label -> (its candidates, moves when offered, whether nothing flipped)
    if memo:
        moved = memo["labels"] != labels
        cand, stale = memo["candidates"], np.zeros(K, dtype=bool)
        stale[memo["labels"][moved]] = stale[labels[moved]] = True
    for _ in range(max_sweeps):
        cand = _candidates(ng, labels, K, rings, stale, cand)
        if memo is not None:
            memo.update(labels=labels, candidates=cand)
        stale = np.zeros(K, dtype=bool)  # labels whose nodes change in this sweep
        changed = False
        # Largest parts first: an order that does not depend on how the input numbers faces or parts.
        for label in np.argsort(-np.bincount(labels, weights=ng.graph.face_area, minlength=K), kind="stable").tolist():
            col = cand[label]
            last = offered.get(label)
            if _OFFERS_REMEMBERED and last is not None and last[0] is col and (last[1] == moves or (last[2] and touched[col].max() <= last[1])):
                continue  # the same cut of the same labels: the same outcome as then
            nodes = col[(col < ng.n_active) & (labels[col] != label)]
            if nodes.size == 0:
                continue
            flip = _best_expansion(ng, labels, cost, label, nodes)
            offered[label] = (col, moves, flip.size == 0)
            if flip.size == 0:
                continue
            new = labels.copy()
            new[flip] = label
            which = np.unique(np.append(labels[flip], label))
            merged = not _connected(ng, new, which)
            if merged:
                new = _merge_islands_of(ng, new, which) if whole else merge_islands(ng.graph, new)
            if new.max() >= K or (keep_all and np.count_nonzero(np.bincount(new, minlength=K)) < K):
                continue
            if np.any(new[ng.n_active:] != labels[ng.n_active:]):
                continue  # made connected by handing a fixed patch to a neighbour: fixed faces keep their part
            at = np.flatnonzero(labels != new)
            edges = ng.edges_at(at)
            delta = _energy_change(ng, labels, new, cost, at, edges)
            if delta < -REFINE_RTOL * max(abs(current), 1.0):
                stale[labels[at]] = stale[new[at]] = True
                labels, current, changed = new, current + delta, True
                whole = whole or merged
                moves += 1
                touched[at] = moves
                touched[ng.pairs[edges]] = moves
        if not changed:
            break
    return labels, moves
