"""Exactness, tie rule, upkeep and error handling of ira.retrieval.

The native engine must return exactly what brute_force_knn returns: identical neighbours in
the identical order, for every metric (both compute the same float32 operations in the
same order); L1/L2 are additionally checked the way other engines would be, up to ties
within a tiny tolerance.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ira import native, retrieval
from ira.buffers import ActionBuffer
from ira.native_update import cpu_flags
from ira.retrieval import KNNIndex, KNNResult, brute_force_knn

REPO = Path(__file__).resolve().parents[1]
KINDS = ("uniform", "saturated", "corners", "grid", "constant", "clustered")


def make_actions(kind: str, m: int, d: int, gen: torch.Generator) -> torch.Tensor:
    """Test data [m, d] in [-1, 1]; several kinds are full of exact duplicates and ties."""
    if kind == "uniform":
        return torch.rand(m, d, generator=gen) * 2 - 1
    if kind == "saturated":  # every dimension at +-1 plus clipped noise: half exactly +-1
        base = torch.randint(0, 2, (m, d), generator=gen).float() * 2 - 1
        return (base + 0.1 * torch.randn(m, d, generator=gen)).clamp(-1, 1)
    if kind == "corners":  # exactly +-1 everywhere: massive ties
        return torch.randint(0, 2, (m, d), generator=gen).float() * 2 - 1
    if kind == "grid":  # five values per dimension: many duplicates and equal distances
        return torch.randint(-2, 3, (m, d), generator=gen).float() / 2
    if kind == "constant":
        return torch.full((m, d), 0.25)
    if kind == "clustered":
        centres = torch.rand(4, d, generator=gen) * 2 - 1
        pick = centres[torch.randint(0, 4, (m,), generator=gen)]
        return (pick + 0.05 * torch.randn(m, d, generator=gen)).clamp(-1, 1)
    raise AssertionError(kind)


def numpy_knn(data: np.ndarray, queries: np.ndarray, k: int, metric: str):
    """Independent reference: float32 loops in numpy, sorted by (distance, row)."""
    e = queries[:, None, :].astype(np.float32) - data[None, :, :].astype(np.float32)
    if metric == "linf":
        dist = np.abs(e).max(axis=2)
    else:
        terms = np.abs(e) if metric == "l1" else e * e
        dist = np.zeros(terms.shape[:2], np.float32)
        for j in range(terms.shape[2]):  # sequential, like the definition
            dist = (dist + terms[:, :, j]).astype(np.float32)
    rows = np.arange(data.shape[0])
    order = np.stack([np.lexsort((rows, dist[b]))[:k] for b in range(dist.shape[0])])
    dist = np.take_along_axis(dist, order, axis=1)
    return (np.sqrt(dist) if metric == "l2" else dist), order


def reference(data: torch.Tensor, queries: torch.Tensor, k: int, metric: str = "linf") -> KNNResult:
    """brute_force_knn on one thread: many small torch ops, which a second thread only slows
    down (and spins for) on a busy machine; the engine under test keeps its threads."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return brute_force_knn(data, queries, k, metric)  # type: ignore[arg-type]
    finally:
        torch.set_num_threads(threads)


def assert_identical(res: KNNResult, ref: KNNResult) -> None:
    assert res.distances.dtype == torch.float32 and res.slots.dtype == torch.int64
    assert torch.equal(res.distances, ref.distances)
    assert torch.equal(res.slots, ref.slots)


def assert_same_up_to_ties(res: KNNResult, ref: KNNResult, rtol: float = 1e-5) -> None:
    """Neighbour sets agree except for points tied with the k-th within a tolerance."""
    torch.testing.assert_close(res.distances, ref.distances, rtol=rtol, atol=1e-7)
    kth = ref.distances[:, -1:]
    margin = rtol * kth + 1e-7
    for b in range(ref.slots.shape[0]):
        sure = ref.distances[b] < kth[b] - margin[b]
        assert set(ref.slots[b][sure].tolist()) <= set(res.slots[b].tolist())
    assert bool((res.distances[:, 1:] >= res.distances[:, :-1]).all())


def filled_buffer(kind: str, n: int, d: int, capacity: int | None = None,
                  seed: int = 0) -> ActionBuffer:
    gen = torch.Generator().manual_seed(seed)
    buf = ActionBuffer(capacity or n, d)
    buf.add(make_actions(kind, n, d, gen))
    return buf


# ------------------------------------------------------------------------- brute force


def test_brute_force_hand_example():
    data = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0], [3.0, 3.0], [1.0, 1.0]])
    q = torch.tensor([[0.0, 0.0]])
    res = brute_force_knn(data, q, 3, "linf")  # distances 0, 1, 2, 3, 1
    assert res.distances.tolist() == [[0.0, 1.0, 1.0]] and res.slots.tolist() == [[0, 1, 4]]
    res = brute_force_knn(data, q, 3, "l1")  # 0, 1, 2, 6, 2: the tie 2/2 goes to row 2
    assert res.distances.tolist() == [[0.0, 1.0, 2.0]] and res.slots.tolist() == [[0, 1, 2]]
    res = brute_force_knn(data, q, 3, "l2")  # 0, 1, 2, sqrt 18, sqrt 2
    assert res.slots.tolist() == [[0, 1, 4]]
    torch.testing.assert_close(res.distances, torch.tensor([[0.0, 1.0, 2.0 ** 0.5]]))


@settings(max_examples=60, deadline=None)
@given(d=st.integers(1, 8), n=st.integers(1, 60), b=st.integers(1, 5),
       metric=st.sampled_from(retrieval.METRICS), kind=st.sampled_from(KINDS),
       seed=st.integers(0, 2**31 - 1), data=st.data())
def test_brute_force_matches_numpy(d, n, b, metric, kind, seed, data):
    k = data.draw(st.integers(1, n))
    gen = torch.Generator().manual_seed(seed)
    points, queries = make_actions(kind, n, d, gen), make_actions(kind, b, d, gen)
    res = brute_force_knn(points, queries, k, metric)
    dist, rows = numpy_knn(points.numpy(), queries.numpy(), k, metric)
    assert res.slots.tolist() == rows.tolist()
    if metric == "l2":  # torch's and numpy's float32 sqrt may differ in the last bit
        np.testing.assert_allclose(res.distances.numpy(), dist, rtol=2e-7)
    else:
        assert res.distances.numpy().tolist() == dist.tolist()


def test_brute_force_chunking_is_invisible(monkeypatch):
    buf = filled_buffer("grid", 5000, 3)
    q = make_actions("grid", 7, 3, torch.Generator().manual_seed(1))
    full = brute_force_knn(buf.actions, q, 20)
    monkeypatch.setattr(retrieval, "_BRUTE_CHUNK_ELEMS", 7 * 333)
    assert_identical(brute_force_knn(buf.actions, q, 20), full)


def test_brute_force_refusals():
    data = torch.zeros(5, 2)
    with pytest.raises(ValueError, match="at least"):
        brute_force_knn(data, torch.zeros(1, 2), 6)
    with pytest.raises(ValueError, match="shape"):
        brute_force_knn(data, torch.zeros(1, 3), 2)
    with pytest.raises(ValueError, match="unknown metric"):
        brute_force_knn(data, torch.zeros(1, 2), 2, "cosine")  # type: ignore[arg-type]


# ---------------------------------------------------------------------- native exactness


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(d=st.integers(1, 21), kind=st.sampled_from(KINDS), metric=st.sampled_from(retrieval.METRICS),
       engine=st.sampled_from(("bitmap", "boxes")), seed=st.integers(0, 2**31 - 1),
       data=st.data())
def test_native_matches_brute_force(d, kind, metric, engine, seed, data):
    n = data.draw(st.sampled_from([12, 50, 400, 3000, 9000]), label="n")
    k = data.draw(st.integers(1, min(16, n - 1)), label="k")
    capacity = data.draw(st.sampled_from([n, max(k + 1, n // 2), max(k + 1, n // 3)]))
    gen = torch.Generator().manual_seed(seed)
    buf = ActionBuffer(capacity, d)
    buf.add(make_actions(kind, n // 2, d, gen))
    if buf.size < k + 1:
        buf.add(make_actions(kind, k + 1, d, gen))
    index = KNNIndex(buf, metric=metric, engine=engine)
    for _ in range(2):  # the buffer rolls (FIFO overwrite) between searches
        buf.add(make_actions(kind, data.draw(st.integers(1, n), label="inserts"), d, gen))
        outside = torch.rand(2, d, generator=gen) * 3 - 1.5  # queries may leave [-1, 1]
        queries = torch.cat([make_actions(kind, 6, d, gen), outside])
        res = index.search(queries, k)
        ref = reference(buf.actions, queries, k, metric)
        assert_identical(res, ref)
        if metric != "linf":
            assert_same_up_to_ties(res, ref)


@pytest.mark.parametrize("kind,d,n,b,engine", [("saturated", 21, 500_000, 12, "bitmap"),
                                               ("uniform", 6, 200_000, 24, "boxes"),
                                               ("saturated", 6, 200_000, 24, "bitmap"),
                                               ("clustered", 12, 200_000, 12, "boxes"),
                                               ("corners", 2, 200_000, 8, "boxes")])
def test_native_exact_on_large_buffers(kind, d, n, b, engine):
    buf = filled_buffer(kind, n, d, seed=d)
    index = KNNIndex(buf, engine=engine)
    gen = torch.Generator().manual_seed(99)
    buf.add(make_actions(kind, 1, d, gen))  # evicts the oldest
    q = make_actions(kind, b, d, gen)
    assert_identical(index.search(q, 10), reference(buf.actions, q, 10))


@pytest.mark.parametrize("metric", retrieval.METRICS)
def test_native_reproduces_l1_l2_bit_for_bit(metric):
    buf = filled_buffer("uniform", 20_000, 13, seed=5)
    q = make_actions("uniform", 64, 13, torch.Generator().manual_seed(6))
    assert_identical(KNNIndex(buf, metric=metric).search(q, 25),
                     reference(buf.actions, q, 25, metric))


@pytest.mark.parametrize("engine", ["bitmap", "boxes"])
def test_large_k_and_threads(engine):
    buf = filled_buffer("grid", 30_000, 4, seed=3)
    q = make_actions("grid", 40, 4, torch.Generator().manual_seed(4))
    ref = reference(buf.actions, q, 300)
    threads = torch.get_num_threads()
    try:
        for t in (1, 2):
            torch.set_num_threads(t)
            assert_identical(KNNIndex(buf, engine=engine).search(q, 300), ref)
    finally:
        torch.set_num_threads(threads)


@pytest.mark.parametrize("kind,d,n,k,metric", [("grid", 3, 20_000, 40, "linf"),
                                                ("saturated", 8, 20_000, 100, "linf"),
                                                ("uniform", 1, 20_000, 30, "l2"),
                                                ("saturated", 19, 16_291, 25, "l1")])
def test_heavy_candidate_lists(kind, d, n, k, metric):
    """Many candidates per chunk: the bound tightens while they are checked, and the rest of
    the chunk is filtered again (several times per chunk) or, where no filter helps (L1 at
    d = 19), checked exhaustively."""
    buf = filled_buffer(kind, n, d, seed=1)
    index = KNNIndex(buf, metric=metric, engine="bitmap")
    gen = torch.Generator().manual_seed(2)
    q = torch.cat([make_actions(kind, 16, d, gen), torch.rand(8, d, generator=gen) * 3 - 1.5])
    index.search_stats(reset=True)
    assert_identical(index.search(q, k), reference(buf.actions, q, k, metric))
    if metric == "linf":
        assert index.search_stats()["refilters"] > 0


@pytest.mark.parametrize("metric", retrieval.METRICS)
def test_safety_net_rescan_is_exact(metric):
    """The unpruned rescan (never needed in practice) is exact too: force it."""
    buf = filled_buffer("saturated", 9000, 5, seed=3)
    q = make_actions("saturated", 12, 5, torch.Generator().manual_seed(4))
    index = KNNIndex(buf, metric=metric, engine="bitmap")
    index._test_flags = 1
    index.search_stats(reset=True)
    assert_identical(index.search(q, 10), reference(buf.actions, q, 10, metric))
    assert index.search_stats()["fallbacks"] > 0


@pytest.mark.parametrize("metric", retrieval.METRICS)
def test_box_engine_follows_a_rolling_buffer_through_snapshots(metric):
    """One insert per search, as in training: the tail fills, snapshots are retaken, and once
    the buffer wraps, slots written since the last snapshot are overwritten again."""
    gen = torch.Generator().manual_seed(7)
    buf = ActionBuffer(700, 3)
    buf.add(make_actions("clustered", 400, 3, gen))
    index = KNNIndex(buf, metric=metric, engine="boxes")
    snapshots = 0
    for step in range(1500):
        buf.add(make_actions("grid" if step % 3 else "clustered", 1, 3, gen))
        tail = index._tail
        if step % 25 == 0:
            q = make_actions("clustered", 4, 3, gen)
            assert_identical(index.search(q, 7), reference(buf.actions, q, 7, metric))
            snapshots += index._tail < tail
    assert snapshots > 0 and index._lib.kbox_tail(index._box) == index._tail


@pytest.mark.parametrize("path", list(retrieval.ISA_FORMS))
def test_every_instruction_set_path_gives_the_same_bits_and_does_the_same_work(path,
                                                                                monkeypatch):
    """Each form of the kernel (a build with only these ISA flags) finds exactly brute
    force's neighbours and counts the same work (search_stats) as the build for this CPU:
    the forms differ in vector width only, never in which boxes, chunks or points they
    visit. Covers both engines, all metrics, the box engine's tail and the bitmaps' dense
    (16 at a time) checks. A CPU without the feature skips that form; the portable one
    always runs."""
    flags, needs = retrieval.ISA_FORMS[path]
    if not needs <= cpu_flags():
        pytest.skip(f"this CPU lacks {', '.join(sorted(needs - cpu_flags()))}")
    libs = {"this CPU's": retrieval.load_native(), path: retrieval.load_native(flags)}
    cases = [("boxes", "saturated", 6, "linf"), ("boxes", "clustered", 3, "l2"),
             ("boxes", "grid", 12, "l1"), ("bitmap", "saturated", 21, "linf"),
             ("bitmap", "corners", 13, "l1"), ("bitmap", "uniform", 17, "l2")]
    for engine, kind, d, metric in cases:
        out = {}
        for name, lib in libs.items():
            monkeypatch.setattr(retrieval, "load_native", lambda lib=lib: lib)
            gen = torch.Generator().manual_seed(d)
            buf = ActionBuffer(30_000, d)
            buf.add(make_actions(kind, 30_000, d, gen))
            index = KNNIndex(buf, metric=metric, engine=engine)
            index.search_stats(reset=True)
            buf.add(make_actions(kind, 1500, d, gen))  # the boxes' tail; bitmap updates
            outside = torch.rand(8, d, generator=gen) * 3 - 1.5
            q = torch.cat([make_actions(kind, 40, d, gen), outside])
            res = index.search(q, 10)
            assert_identical(res, reference(buf.actions, q, 10, metric))
            out[name] = res, index.search_stats()
        (a, work_a), (b, work_b) = out.values()
        assert torch.equal(a.distances, b.distances) and torch.equal(a.slots, b.slots)
        assert work_a == work_b, (engine, kind, d, metric)
        assert work_a["candidates"] > 0


def test_box_engine_prunes():
    """On clustered data a query checks a small share of the buffer (boxes do their job)."""
    buf = filled_buffer("clustered", 100_000, 6, seed=8)
    index = KNNIndex(buf, engine="boxes")
    q = make_actions("clustered", 32, 6, torch.Generator().manual_seed(9))
    index.search_stats(reset=True)
    assert_identical(index.search(q, 10), reference(buf.actions, q, 10))
    stats = index.search_stats()
    assert 10 <= stats["candidates"] / 32 < 0.02 * buf.size


@pytest.mark.parametrize("engine", ["bitmap", "boxes"])
def test_tiny_and_subnormal_distances(engine):
    """Actions a few ulps apart near 0 (subnormal differences): exact all the same."""
    gen = torch.Generator().manual_seed(10)
    buf = ActionBuffer(6000, 3)
    buf.add((torch.rand(6000, 3, generator=gen) - 0.5) * 1e-37)
    q = torch.cat([(torch.rand(8, 3, generator=gen) - 0.5) * 1e-37, torch.zeros(1, 3)])
    assert_identical(KNNIndex(buf, engine=engine).search(q, 10), reference(buf.actions, q, 10))


@pytest.mark.parametrize("engine", ["bitmap", "boxes"])
@pytest.mark.parametrize("metric", retrieval.METRICS)
def test_overflowing_distances_are_ordered_by_slot(engine, metric):
    """Finite actions whose distance overflows float32 (+inf): fewer than k points at a
    finite distance; the rest of the list is the smallest other slots, as brute force has
    them (the bitmap engine used to leave those entries unwritten)."""
    buf = ActionBuffer(20, 1)
    buf.add(torch.zeros(20, 1))
    q = torch.tensor([[2e19]])  # L2's square overflows; L-inf / L1 stay finite
    res = KNNIndex(buf, metric=metric, engine=engine).search(q, 3)
    assert res.slots.tolist() == [[0, 1, 2]]
    assert_identical(res, reference(buf.actions, q, 3, metric))
    mixed = ActionBuffer(40, 2)  # 10 points at distance 0, 30 at +inf (3e38 - -3e38)
    mixed.add(torch.cat([torch.tensor([[-3e38, 0.0]]).expand(30, 2),
                         torch.tensor([[3e38, 0.0]]).expand(10, 2)]))
    q = torch.tensor([[3e38, 0.0], [-3e38, 0.0], [0.0, 0.0]])
    res = KNNIndex(mixed, metric=metric, engine=engine).search(q, 12)
    assert res.slots[0].tolist() == [*range(30, 40), 0, 1]
    assert_identical(res, reference(mixed.actions, q, 12, metric))


def test_engine_choice():
    assert KNNIndex(filled_buffer("uniform", 50, 6)).engine == "boxes"
    assert KNNIndex(filled_buffer("uniform", 50, 12)).engine == "boxes"
    assert KNNIndex(filled_buffer("uniform", 50, 13)).engine == "bitmap"
    assert KNNIndex(filled_buffer("uniform", 50, 6), backend="torch").engine is None
    with pytest.raises(ValueError, match="unknown engine"):
        KNNIndex(filled_buffer("uniform", 50, 2), engine="faiss")  # type: ignore[arg-type]


# ---------------------------------------------------------------------------- tie rule


@pytest.mark.parametrize("engine", ["bitmap", "boxes"])
def test_all_equal_buffer_returns_first_slots(engine):
    buf = filled_buffer("constant", 5000, 3)
    for metric in retrieval.METRICS:
        res = KNNIndex(buf, metric=metric, engine=engine).search(torch.full((4, 3), -0.5), 10)
        assert res.slots.tolist() == [list(range(10))] * 4
        assert len(set(res.distances.flatten().tolist())) == 1


@pytest.mark.parametrize("engine", ["bitmap", "boxes"])
def test_ties_follow_slot_order_after_wrapping(engine):
    """After the FIFO wraps, the newest actions sit in low slots: ties go to them."""
    buf = ActionBuffer(100, 2)
    buf.add(torch.zeros(150, 2))  # slots 0..49 hold the newest 50
    index = KNNIndex(buf, engine=engine)
    res = index.search(torch.zeros(1, 2), 5)
    assert res.slots.tolist() == [[0, 1, 2, 3, 4]] and res.distances.tolist() == [[0.0] * 5]


@pytest.mark.parametrize("engine", ["bitmap", "boxes"])
def test_saturated_one_dimensional_atoms(engine):
    """d = 1 with half the actions exactly at +-1: ties at the k-th are resolved by slot."""
    gen = torch.Generator().manual_seed(0)
    buf = ActionBuffer(50_000, 1)
    buf.add(make_actions("saturated", 50_000, 1, gen))
    q = torch.tensor([[1.0], [0.99999], [-1.0], [0.95], [2.0]])
    assert_identical(KNNIndex(buf, engine=engine).search(q, 10), reference(buf.actions, q, 10))


# --------------------------------------------------------------------------- FIFO upkeep


@pytest.mark.parametrize("engine", ["bitmap", "boxes"])
def test_rolling_buffer_forgets_evicted_actions(engine):
    buf = ActionBuffer(1000, 4)
    gen = torch.Generator().manual_seed(0)
    buf.add(make_actions("uniform", 1000, 4, gen))
    index = KNNIndex(buf, engine=engine)
    special = torch.full((1, 4), 0.123)
    buf.add(special)
    slot = (buf.ptr - 1) % buf.capacity
    res = index.search(special, 3)
    assert res.slots[0, 0].item() == slot and res.distances[0, 0].item() == 0.0
    for m in (1, 7, 256, 300, 436):  # one full turnover in batches of mixed sizes
        buf.add(make_actions("uniform", m, 4, gen))
        res = index.search(special, 3)
        assert_identical(res, reference(buf.actions, special, 3))
    assert res.distances[0, 0].item() > 0.0  # the special action has been evicted


@pytest.mark.parametrize("engine", ["bitmap", "boxes"])
def test_growing_buffer_with_rebuilds(engine):
    """Built on an empty buffer, the index follows it through many inserts and rebuilds."""
    buf = ActionBuffer(20_000, 5)
    index = KNNIndex(buf, engine=engine)
    gen = torch.Generator().manual_seed(1)
    for m in (11, 1, 500, 3000, 7000, 1, 12_000, 30_000, 1):
        buf.add(make_actions("saturated", m, 5, gen))
        q = make_actions("saturated", 8, 5, gen)
        assert_identical(index.search(q, 10), reference(buf.actions, q, 10))


@pytest.mark.parametrize("engine", ["bitmap", "boxes"])
def test_rebuild_after_loading_a_checkpoint_gives_identical_results(engine):
    buf = filled_buffer("saturated", 8000, 6, capacity=6000, seed=2)
    q = make_actions("saturated", 16, 6, torch.Generator().manual_seed(3))
    before = KNNIndex(buf, engine=engine).search(q, 10)
    other = filled_buffer("uniform", 6000, 6, seed=9)
    index = KNNIndex(other, engine=engine)
    other.load_state_dict(buf.state_dict())
    index.rebuild()
    assert_identical(index.search(q, 10), before)
    assert_identical(KNNIndex(other, engine=engine).search(q, 10), before)


def test_torch_backend_matches_native():
    buf = filled_buffer("clustered", 6000, 7, capacity=5000, seed=4)
    q = make_actions("clustered", 20, 7, torch.Generator().manual_seed(5))
    for metric in retrieval.METRICS:
        assert_identical(KNNIndex(buf, metric=metric, backend="torch").search(q, 10),
                         KNNIndex(buf, metric=metric, backend="native").search(q, 10))


def test_queries_may_be_non_contiguous_and_empty():
    buf = filled_buffer("uniform", 2000, 3)
    index = KNNIndex(buf)
    q = (torch.rand(3, 9) * 2 - 1).t()[:, :3]  # a strided view [9, 3]
    assert not q.is_contiguous()
    assert_identical(index.search(q, 4), reference(buf.actions, q.contiguous(), 4))
    empty = index.search(torch.zeros(0, 3), 4)
    assert empty.distances.shape == (0, 4) and empty.slots.shape == (0, 4)


# ------------------------------------------------------------------------------- errors


def test_refusals():
    buf = ActionBuffer(100, 3)
    buf.add(torch.zeros(10, 3))
    index = KNNIndex(buf)
    with pytest.raises(ValueError, match="need at least 11"):
        index.search(torch.zeros(1, 3), 10)  # size < k + 1
    with pytest.raises(ValueError, match="positive int"):
        index.search(torch.zeros(1, 3), 0)
    with pytest.raises(ValueError, match=r"shape \[B, 3\]"):
        index.search(torch.zeros(2, 4), 2)
    with pytest.raises(ValueError, match="float32"):
        index.search(torch.zeros(2, 3, dtype=torch.float64), 2)
    with pytest.raises(ValueError, match="move them"):
        index.search(torch.zeros(2, 3, device="meta"), 2)
    with pytest.raises(ValueError, match="NaN or inf"):
        index.search(torch.tensor([[0.0, float("nan"), 0.0]]), 2)
    with pytest.raises(ValueError, match="NaN or inf"):
        index.search(torch.tensor([[0.0, float("inf"), 0.0]]), 2)
    with pytest.raises(ValueError, match="unknown metric"):
        KNNIndex(buf, metric="cosine")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown backend"):
        KNNIndex(buf, backend="faiss")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="backend='torch'"):
        KNNIndex(buf, device="cuda:0", backend="native")


@pytest.mark.parametrize("engine", ["bitmap", "boxes"])
def test_non_finite_buffer_actions_are_refused(engine):
    buf = ActionBuffer(100, 2)
    buf.add(torch.rand(50, 2))
    index = KNNIndex(buf, engine=engine)
    buf.add(torch.tensor([[float("nan"), 0.0]]))
    with pytest.raises(ValueError, match="NaN or inf"):
        index.search(torch.zeros(1, 2), 3)


# --------------------------------------------------------------------- native build


def test_cache_dir_falls_back_when_home_is_unusable(monkeypatch, tmp_path):
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    monkeypatch.setenv("HOME", "")
    path = native.cache_dir()
    assert path.is_dir() and os.access(path, os.W_OK)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    assert native.cache_dir() == tmp_path / "cache" / "ira"


def test_native_build_from_a_clean_home_by_two_processes_at_once(tmp_path):
    script = ("import torch; from ira.buffers import ActionBuffer; "
              "from ira.retrieval import KNNIndex, brute_force_knn; "
              "b = ActionBuffer(3000, 4); b.add(torch.rand(3000, 4)); q = torch.rand(5, 4); "
              "r = KNNIndex(b).search(q, 3); e = brute_force_knn(b.actions, q, 3); "
              "assert torch.equal(r.slots, e.slots); print('ok')")
    env = {k: v for k, v in os.environ.items() if k != "XDG_CACHE_HOME"}
    env.update(HOME=str(tmp_path), PYTHONPATH=str(REPO))
    procs = [subprocess.Popen([sys.executable, "-c", script], env=env, cwd=tmp_path,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    for p in procs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0 and out.strip() == "ok", err
    built = list((tmp_path / ".cache" / "ira").glob("knn-*.so"))
    assert len(built) == 1 and not list((tmp_path / ".cache" / "ira").glob(".knn-*"))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_index_matches_cpu():
    buf = filled_buffer("saturated", 50_000, 6, capacity=40_000, seed=7)
    q = make_actions("saturated", 64, 6, torch.Generator().manual_seed(8))
    for metric in retrieval.METRICS:
        index = KNNIndex(buf, metric=metric, device="cuda")
        buf.add(torch.zeros(3, 6))
        res = index.search(q.cuda(), 10)
        ref = reference(buf.actions, q, 10, metric)
        assert torch.equal(res.slots.cpu(), ref.slots) if metric == "linf" else True
        assert_same_up_to_ties(KNNResult(res.distances.cpu(), res.slots.cpu()), ref)
        got = index.gather(res.slots)  # from the device copy, without a trip to the host
        assert got.device.type == "cuda" and torch.equal(got.cpu(), buf.data[res.slots.cpu()])
