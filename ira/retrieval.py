"""Exact k-nearest-neighbour retrieval from the explored-action buffer (IRA, Eq. 5-6).

Every gradient update IRA needs, for a batch of B query actions pi(s) ([B, d] float32), the
exact k nearest actions among the n actions of the explored-action buffer (an
`ira.buffers.ActionBuffer`), under the Chebyshev (L-inf, the paper's), L1 or L2 distance.

Definition (the reference, `brute_force_knn`)
---------------------------------------------
All arithmetic is float32, round-to-nearest, one rounding per operation, in this order:

    e_j  = fl(q_j - a_j)                                  j = 0 .. d-1
    linf = max_j |e_j|                                    (max itself never rounds)
    l1   = fl(...fl(fl(|e_0| + |e_1|) + |e_2|) ... )      sequential, left to right
    s    = fl(...fl(fl(e_0 e_0) + fl(e_1 e_1)) ... )      sequential; each square rounded
    l2   = torch.sqrt(s)                                  order and ties are decided on s

Tie rule: neighbours are ordered by (distance, slot) ascending (by (s, slot) for L2), slot
being the row of `buffer.data`. The result is thus a pure function of (buffer contents,
queries, k, metric). For L-inf the float32 distance is reproducible bit for bit by any
implementation, so results are identical to brute force, ties included. For L1/L2 the sum
order matters in the last bit; the native kernel uses exactly the order above (compiled
with -ffp-contract=off: no fused multiply-adds) and also matches brute force bit for bit,
but other engines (cdist, a GPU kernel) agree only up to ties within a few ulps. L2 ranks
by s because square roots are not correctly rounded everywhere (torch's float32 sqrt on the
CPU can differ from IEEE's by an ulp), while s is.

The native engines (CPU, ira/_knn.c)
------------------------------------
Two indexes answer the same searches exactly; KNNIndex picks by the action dimension
(`engine="auto"`: boxes for d <= 12, bitmaps above, from `tools/bench_retrieval.py
--engines bitmap,boxes`; either can be forced with `engine=`).

Boxes (d <= 12). The buffer's actions are copied in a k-d order (median splits on the
dimension of largest spread, by (coordinate, slot) so that equal actions are split by slot)
into blocks of 16 points, 16 blocks forming a superblock, each with its bounding box and
smallest slot; coordinates and boxes are stored by dimension so that one AVX-512
instruction (two AVX2 ones on CPUs without AVX-512) treats 16 points or 16 boxes. A search
computes, for each query, a lower bound on its distance to every superblock box, checks the
nearest superblock, and then, nearer half first, every superblock and inside it every block
whose bound does not exceed the current k-th distance (or equals it while the box's
smallest slot is below the k-th's slot), and the exact distances of all 16 points of such a
block at once. The list is kept in (distance, slot) order, which is the tie rule. Why the
bound is safe: for a box [lo_j, hi_j] the gap g_j = max(fl(lo_j - q_j), fl(q_j - hi_j), 0)
is at most |fl(q_j - a_j)| for every a_j in it (fl(q - a) is monotone in a), and the bound
combines the g_j with the same operations as the distance (max, or the sequential sum of
g_j or of fl(g_j g_j)), which are monotone in each term; so no point in a box is closer
than its bound, and a skipped box holds nothing that could enter the list. Upkeep: inserts
since the snapshot go to a tail of up to 4096 points (a quarter of the buffer while it is
small) in blocks of their own, in time order, whose boxes grow with each point; the old
entry of an overwritten slot is switched off in its block's lane mask (boxes never shrink,
so they stay supersets). A full tail triggers a new snapshot (0.06-0.3 s at n = 2e5
depending on d and the data, i.e. 15-70 us per insert amortised). Trained policies' actions
sit in tight clusters, which boxes fit well: on the study's runs the box engine checks ~800
points per query and searches 5x faster than the bitmaps (bench/real_data.py).

Bitmaps (d > 12). Index: per dimension j up to `nbmax` sorted boundaries beta_j0 < beta_j1
< ... (quantiles of a sample of the buffer; a value holding a large share of the points,
like actions clipped to exactly +-1, gets a bin of its own) and for every boundary a
bitmap over slots, G[j][i] = {s : data[s, j] >= beta_ji}, stored by chunks of 4096 slots.

Filter: a point at distance < t from q has |e_j| < t in every dimension (the max, or a sum
of non-negative terms, is never below one of its terms, also after rounding; for L2 a
margin of 2^-20 covers the square root). Since fl(q - a) is monotone in a, the floats a_j
with |fl(q_j - a_j)| < t form an interval [lo_j, hi_j], computed exactly. "a_j >= lo_j"
implies membership of one bitmap, "a_j <= hi_j" non-membership of another; ANDing these
(most selective first, 512 slots per AVX-512 instruction or 256 per AVX2 one, a chunk at a
time) leaves a superset of the points that could still enter the k nearest. Each survivor
gets its exact distance as defined above, with an early exit once a partial max/sum reaches
the current k-th (partial results only grow). Exact intervals (not a rounding margin)
matter for ties: with half the actions of a saturated policy at exactly +-1, the points
tied with the k-th must be filtered out, not checked one by one.

Search: t starts as the k-th smallest exact distance from q to a strided sample of the buffer
(an upper bound on the true k-th distance, since the sample is part of the buffer; points with
distance <= t are accepted until k are found) and then is the current k-th distance, accepting
only points strictly closer. Slots are scanned in increasing order, so among equal distances
the smaller slot is found first and kept: that is the tie rule. The filter follows t as it
shrinks (also in the middle of a chunk, when many candidates are left). Nothing that could
enter the k nearest is ever pruned, so the result is exact; a search that still ended with
fewer than k (impossible by the argument above) would rescan without pruning. Queries are
split into blocks that scan the chunks in step, so each chunk's bitmaps are reused from
cache; blocks run on torch.get_num_threads() threads.

L1 and L2 use the same filter, which is much weaker for them (the L1 ball of radius t is far
smaller than the box |e_j| < t), so their survivors are often many: those are checked 16 at
a time with AVX-512 (or AVX2) from a by-dimension copy of the buffer that the index keeps for these
metrics. They are exact but, at high d, an order of magnitude slower than L-inf.

Why the bitmaps are fast: L-inf is a conjunction over dimensions, and explored actions are often
saturated and clustered, which trees handle badly in high dimension (no single split
separates them; scipy's cKDTree takes >1 s at d = 21), but a conjunction of bitmaps empties
a chunk after ~10 ANDs.

Upkeep: the index follows `buffer.count`; `sync()` (called by `search`) re-encodes only the
slots written since the last sync (`buffer.slots_since`), a few bit flips per dimension per
action. The boundaries are re-chosen by a full rebuild (~0.1-0.3 s at n = 5e5) once as many
actions were inserted since the last build as the buffer held then: at each doubling while it
fills, once per full turnover afterwards, i.e. < 1 us per insert amortised.

State and checkpoints: the index holds no information beyond the buffer, and its results do
not depend on the boundaries, the sample, the k-d order or the tail, so a rebuild from the
buffer gives identical results (with either engine): there is no state_dict. After
`buffer.load_state_dict` (or any write to `buffer.data` not made through `buffer.add`)
build a new index or call `rebuild()`.

Without a C compiler (backend="scipy")
--------------------------------------
scipy's cKDTree over a snapshot of the buffer (float64), the actions written since then in
a brute-force tail (re-snapshot every 2048 inserts), and the tree's entries of overwritten
slots masked off. The tree proposes candidates; each gets its float32 distance as defined
above, and the k best by (distance, slot) are the answer once the tree certifies that
every point it did not propose is farther: the last proposed point's float64 distance D,
shrunk by the rounding of both definitions (float32: (2d + 8) u32 relative, which covers
the sequential sums; float64: negligible but counted), must exceed the k-th float32
distance (for L2 the squares are compared). Rows that fail ask the tree for four times as
many candidates, up to all of them. So it returns exactly what brute force returns, bit
for bit, ties included. As training uses it (one insert and one search of 256 queries per
update, n = 2e5, d = 6) it is 16-19x slower than the native engine
(bench/archive/retrieval/scipy_fallback.log) and far slower at d >= 12, where trees barely
prune: it is the fallback "auto" takes, with a one-line notice, when no C compiler is found
and no cached build exists.

CUDA and backend="torch"
------------------------
On a CUDA device (and with backend="torch" on the CPU) the search is `brute_force_knn`,
chunked brute force in torch, which is cheap on a GPU; on CUDA the index keeps a device copy
of the buffer (`buffers.DeviceMirror`) that `sync()` updates incrementally, and `gather`
reads the neighbours from it. backend="torch" is never chosen silently: "auto" means
native on the CPU (scipy, with a notice, if there is no compiler) and torch on a GPU; a
native build that fails for any other reason raises.

Build: ira/_knn.c is compiled on first use with the system gcc (-O3 -march=native) into a
cache directory, keyed by source, flags and CPU, safely for concurrent processes; a cached
build is used without a compiler (ira/native.py).
"""

from __future__ import annotations

import ctypes
import dataclasses
import sys
import weakref
from collections.abc import Sequence
from pathlib import Path
from typing import Literal, NoReturn

import torch

from ira import native
from ira.buffers import ActionBuffer, DeviceMirror
from ira.native import NativeBuildError  # noqa: F401  (raised by load_native)

Metric = Literal["linf", "l1", "l2"]
Backend = Literal["auto", "native", "torch", "scipy"]
Engine = Literal["auto", "bitmap", "boxes"]

METRICS: tuple[str, ...] = ("linf", "l1", "l2")
BACKENDS: tuple[str, ...] = ("auto", "native", "torch", "scipy")
ENGINES: tuple[str, ...] = ("auto", "bitmap", "boxes")
_METRIC_CODE = {"linf": 0, "l1": 1, "l2": 2}

_SOURCE = Path(__file__).with_name("_knn.c")
_ABI = 8  # must match KNN_ABI in _knn.c
_MAX_NATIVE_DIM = 64  # the kernel's per-query term buffer holds 2 * 64 terms
_SAMPLE_SIZE = 2048  # strided sample for the initial bound on the k-th distance
_QUERY_BLOCK = 64  # queries per work item; each block streams the bitmaps once
_BOUNDARY_SAMPLE = 16384  # points used to choose the bin boundaries
_MIN_REBUILD = 1024  # never re-choose boundaries more often than every this many inserts
_BRUTE_CHUNK_ELEMS = 1 << 18  # brute force on the CPU: B * chunk distances at a time (L2-sized)
_BRUTE_CHUNK_ELEMS_CUDA = 1 << 24  # on a GPU: fewer, larger launches
_BOX_MAX_DIM = 12  # engine="auto": boxes up to this many action dimensions, bitmaps above
_BOX_TAIL = 4096  # the box engine's tail: inserts between two snapshots, at most
_BOX_SUPER = 256  # points per superblock (SP in _knn.c)
# _knn.c's three widths of its 16-lane vector type v16 (and bitmap block blk_t): form ->
# (the `arch` flags of load_native that build it alone, the /proc/cpuinfo flags it needs to
# run); for tests and benchmarks
ISA_FORMS: dict[str, tuple[tuple[str, ...], frozenset[str]]] = {
    "plain C": ((), frozenset()),
    "AVX2": (("-mavx2",), frozenset({"avx2"})),
    "AVX-512": (("-mavx512f", "-mavx512bw", "-mavx512dq"),
                frozenset({"avx512f", "avx512bw", "avx512dq"})),
}


@dataclasses.dataclass(frozen=True)
class KNNResult:
    """distances [B, k] float32, ascending; slots [B, k] int64 rows of buffer.data."""

    distances: torch.Tensor
    slots: torch.Tensor


# ---------------------------------------------------------------------------------- checks


def _check_metric(metric: str) -> None:
    if metric not in METRICS:
        raise ValueError(f"unknown metric {metric!r}: use one of {', '.join(METRICS)}")


def _check_k(k: int, n: int, need: int) -> None:
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ValueError(f"k must be a positive int, got {k!r}")
    if n < need:
        raise ValueError(
            f"cannot retrieve k={k} neighbours from {n} actions: need at least {need}; "
            "fill the buffer further (or lower k) before searching")


def _check_queries(queries: torch.Tensor, d: int, device: torch.device) -> None:
    if not isinstance(queries, torch.Tensor):
        raise ValueError(f"queries must be a torch.Tensor, got {type(queries).__name__}")
    if queries.dim() != 2 or queries.shape[1] != d:
        raise ValueError(f"queries must have shape [B, {d}], got {list(queries.shape)}")
    if queries.dtype != torch.float32:
        raise ValueError(f"queries must be float32, got {queries.dtype}: call .float() first")
    if queries.device != device:
        raise ValueError(f"queries are on {queries.device} but the index is on {device}: "
                         f"move them with .to('{device}')")
    if queries.shape[0] > 0 and not bool(torch.isfinite(queries).all()):
        raise ValueError("queries contain NaN or inf: check the policy output")


# ---------------------------------------------------------------------------- brute force


def _pairwise(data: torch.Tensor, queries: torch.Tensor, metric: str) -> torch.Tensor:
    """Distances [B, c] between queries [B, d] and data [c, d] (squared for l2)."""
    acc = torch.zeros(queries.shape[0], data.shape[0], dtype=torch.float32,
                      device=queries.device)
    columns = data.t().contiguous()  # [d, c]
    e = torch.empty_like(acc)
    for j in range(data.shape[1]):
        torch.sub(queries[:, j:j + 1], columns[j].unsqueeze(0), out=e)  # fl(q_j - a_j)
        if metric == "l2":
            e.mul_(e)
        else:
            e.abs_()
        if metric == "linf":
            torch.maximum(acc, e, out=acc)
        else:
            acc.add_(e)
    return acc


def brute_force_knn(data: torch.Tensor, queries: torch.Tensor, k: int,
                    metric: Metric = "linf") -> KNNResult:
    """The reference: exact k nearest rows of data [n, d] for queries [B, d].

    Distances follow the module docstring's definition; order is (distance, row) ascending.
    Works on any device (data and queries on the same one); memory is bounded by chunking
    the data (B * chunk distances at a time: 256K on the CPU, 16M on a GPU). Returns
    distances [B, k] float32 and slots [B, k] int64 (rows of data). Requires n >= k.
    """
    _check_metric(metric)
    if data.dim() != 2:
        raise ValueError(f"data must have shape [n, d], got {list(data.shape)}")
    n, d = data.shape
    _check_k(k, n, k)
    _check_queries(queries, d, data.device)
    if data.dtype != torch.float32:
        raise ValueError(f"data must be float32, got {data.dtype}")
    b = queries.shape[0]
    elems = _BRUTE_CHUNK_ELEMS if data.device.type == "cpu" else _BRUTE_CHUNK_ELEMS_CUDA
    chunk = max(k, 64, elems // max(b, 1))
    best = torch.empty(b, 0, dtype=torch.int64, device=data.device)
    for start in range(0, n, chunk):
        block = data[start:start + chunk]
        dist = _pairwise(block, queries, metric)
        # Non-negative float32 bits order like the floats, so (bits << 32) | row is a unique
        # integer key whose order is exactly (distance, row): topk then has no ties.
        rows = torch.arange(start, start + block.shape[0], device=data.device)
        key = (dist.view(torch.int32).to(torch.int64) << 32) | rows
        kk = min(k, key.shape[1])
        part = torch.topk(key, kk, dim=1, largest=False, sorted=False).values
        merged = torch.cat([best, part], dim=1)
        best = torch.topk(merged, min(k, merged.shape[1]), dim=1, largest=False,
                          sorted=True).values
    distances = (best >> 32).to(torch.int32).view(torch.float32)
    if metric == "l2":
        distances = distances.sqrt()
    slots = best & 0xFFFFFFFF
    return KNNResult(distances=distances.contiguous(), slots=slots.contiguous())


# --------------------------------------------------------------------------- native build


def load_native(arch: Sequence[str] | None = None) -> ctypes.CDLL:
    """Compiles (once, cached on disk; see ira/native.py) and loads the k-NN kernel.

    `arch`: instruction-set flags for one of the kernel's code paths (("-mavx2",): AVX2,
    (): plain C), for tests and benchmarks; None builds for this CPU (-march=native).
    """
    lib = native.load(_SOURCE, "knn", _ABI, "native k-NN kernel",
                      "--config.ira.retrieval_backend=scipy", arch)
    _declare(lib)
    return lib


def _declare(lib: ctypes.CDLL) -> None:
    p, i32, i64 = ctypes.c_void_p, ctypes.c_int32, ctypes.c_int64
    lib.knn_chunk_size.restype = ctypes.c_int
    lib.knn_stats_size.restype = ctypes.c_int
    lib.knn_build.argtypes = [p, p, i64, i32]
    lib.knn_build.restype = i64
    lib.knn_update.argtypes = [p, p, i64, i64]
    lib.knn_update.restype = i64
    lib.knn_search.argtypes = [p, p, i64, p, i64, i32, i32, p, p, i32, i32, p, i32]
    lib.knn_search.restype = i64
    lib.kbox_new.argtypes = [i64, i32, i64]
    lib.kbox_new.restype = p
    lib.kbox_free.argtypes = [p]
    lib.kbox_free.restype = None
    lib.kbox_build.argtypes = [p, p, i64]
    lib.kbox_build.restype = i64
    lib.kbox_update.argtypes = [p, p, i64, i64]
    lib.kbox_update.restype = i64
    lib.kbox_tail.argtypes = [p]
    lib.kbox_tail.restype = i64
    lib.kbox_search.argtypes = [p, p, i64, i32, i32, p, p, i32, p]
    lib.kbox_search.restype = i64


class _IndexStruct(ctypes.Structure):
    """Mirror of `knn_index` in _knn.c; the arrays are tensors owned by the KNNIndex."""

    _fields_ = [
        ("capacity", ctypes.c_int64), ("d", ctypes.c_int32), ("nbmax", ctypes.c_int32),
        ("bounds", ctypes.c_void_p), ("nb", ctypes.c_void_p), ("sel", ctypes.c_void_p),
        ("bits", ctypes.c_void_p), ("codes", ctypes.c_void_p), ("m", ctypes.c_int32),
        ("sample_n", ctypes.c_int64), ("sample", ctypes.c_void_p), ("soa", ctypes.c_void_p),
    ]


# ---------------------------------------------------------------------------------- index


def _boundaries_per_dim(d: int) -> int:
    """Bitmaps per dimension: fine bins where few dimensions must do all the filtering, few
    where many dimensions share it and the bitmaps' memory traffic dominates (measured)."""
    return 255 if d == 1 else 127 if d == 2 else 63 if d <= 4 else 31


def _choose_boundaries(col: torch.Tensor, nbmax: int) -> torch.Tensor:
    """Sorted float32 boundaries (at most nbmax) from a sorted sample column [m].

    Quantiles of the sample, deduplicated; a value holding more than a bin's share of the
    sample (e.g. actions clipped to exactly +-1) also gets the boundary just above it, so that
    it forms a bin of its own.
    """
    m = col.shape[0]
    inf = torch.tensor(float("inf"))
    nq = nbmax
    while True:
        idx = (torch.arange(1, nq + 1) * m) // (nq + 1)
        cand = torch.unique(col[idx])
        count = (torch.searchsorted(col, cand, right=True)
                 - torch.searchsorted(col, cand, right=False))
        heavy = cand[count * (nq + 1) > m]
        bounds = torch.unique(torch.cat([cand, torch.nextafter(heavy, inf)]))
        bounds = bounds[bounds > col[0]]  # a boundary at the minimum separates nothing
        if bounds.numel() <= nbmax or nq <= 1:
            return bounds[:nbmax]
        nq -= max(1, bounds.numel() - nbmax)


def _dist32(queries: torch.Tensor, points: torch.Tensor, metric: str) -> torch.Tensor:
    """The definition's float32 distances (squared for l2) of queries [B, d] to points
    [B, m, d]: [B, m], the same operations in the same order as _pairwise."""
    acc = torch.zeros(points.shape[:2])
    for j in range(points.shape[2]):
        e = queries[:, j:j + 1] - points[:, :, j]
        e = e * e if metric == "l2" else e.abs()
        acc = torch.maximum(acc, e) if metric == "linf" else acc + e
    return acc


_KD_TAIL = 2048  # scipy engine: inserts between two tree snapshots


class _TreeSearch:
    """backend="scipy": exact k-NN with no compiler (module docstring). cKDTree over a
    snapshot, a brute-force tail of the slots written since, float32 re-ranking."""

    def __init__(self, buffer: ActionBuffer, metric: str):
        from scipy.spatial import cKDTree  # a dependency already; imported only when used

        self._tree_class = cKDTree
        self.buffer, self.metric = buffer, metric
        self.p = {"linf": float("inf"), "l1": 1.0, "l2": 2.0}[metric]
        d = buffer.act_dim
        self.shrink = (1 - (2 * d + 8) * 2.0 ** -24) * (1 - (d + 8) * 2.0 ** -52)
        self.tree = None
        self.seen = 0

    def sync(self) -> None:
        buf = self.buffer
        new = buf.count - self.seen
        if self.tree is None or new < 0 or new >= buf.capacity \
                or len(self.tail) + new > _KD_TAIL:
            self._snapshot()
        elif new > 0:
            slots = buf.slots_since(self.seen).numpy()
            self.stale[slots[slots < self.n]] = True
            self.tail.update(slots.tolist())
            self.seen = buf.count

    def _snapshot(self) -> None:
        import numpy as np

        buf = self.buffer
        self.n = buf.size
        self.tree = self._tree_class(buf.actions.numpy().astype(np.float64), leafsize=16,
                                     balanced_tree=False, compact_nodes=False)
        self.stale = np.zeros(buf.capacity, dtype=bool)
        self.tail: set[int] = set()
        self.seen = buf.count

    def search(self, queries: torch.Tensor, k: int) -> KNNResult:
        import numpy as np

        self.sync()
        data = self.buffer.data
        b = queries.shape[0]
        tail = torch.tensor(sorted(self.tail), dtype=torch.int64)
        t_dist = _dist32(queries, data[tail].expand(b, -1, -1), self.metric)
        t_key = (t_dist.view(torch.int32).to(torch.int64) << 32) | tail  # [B, T]
        if self.n == 0:  # everything was written after the snapshot
            best = torch.topk(t_key, k, dim=1, largest=False, sorted=True).values
        else:
            best = torch.empty(b, k, dtype=torch.int64)
        todo = torch.arange(b) if self.n else torch.arange(0)
        qn = queries.numpy().astype(np.float64)
        kk = min(self.n, 2 * k + 8)
        while todo.numel():
            dist64, idx = self.tree.query(qn[todo.numpy()], kk, p=self.p)
            dist64, idx = dist64.reshape(todo.numel(), -1), idx.reshape(todo.numel(), -1)
            slots = torch.from_numpy(idx.astype(np.int64))
            d32 = _dist32(queries[todo], data[slots], self.metric)
            key = (d32.view(torch.int32).to(torch.int64) << 32) | slots
            key[torch.from_numpy(self.stale[idx])] = torch.iinfo(torch.int64).max
            top = torch.topk(torch.cat([key, t_key[todo]], 1), k, dim=1, largest=False,
                             sorted=True).values
            kth = (top[:, -1] >> 32).to(torch.int32).view(torch.float32).double().numpy()
            last = dist64[:, -1] if self.metric != "l2" else dist64[:, -1] ** 2
            ok = torch.from_numpy((last * self.shrink > kth) | (kk >= self.n))
            best[todo[ok]] = top[ok]
            todo, kk = todo[~ok], min(self.n, 4 * kk)
        distances = (best >> 32).to(torch.int32).view(torch.float32)
        if self.metric == "l2":
            distances = distances.sqrt()
        return KNNResult(distances.contiguous(), (best & 0xFFFFFFFF).contiguous())


def _notice_no_compiler(error: Exception) -> None:
    print(f"notice: {str(error).split(':')[0]}, so the k-NN search runs on scipy's cKDTree "
          "(exact, ~15-20x slower than the native engine): install gcc for the native one, "
          "or set --config.ira.retrieval_backend=scipy to choose this without the notice",
          file=sys.stderr, flush=True)


class KNNIndex:
    """Exact k-NN over an ActionBuffer that follows the buffer's inserts incrementally.

    See the module docstring for the definition, tie rule and algorithm.
    """

    def __init__(self, buffer: ActionBuffer, metric: Metric = "linf",
                 device: str | torch.device = "cpu", backend: Backend = "auto",
                 engine: Engine = "auto"):
        _check_metric(metric)
        if backend not in BACKENDS:
            raise ValueError(f"unknown backend {backend!r}: use one of {', '.join(BACKENDS)}")
        if engine not in ENGINES:
            raise ValueError(f"unknown engine {engine!r}: use one of {', '.join(ENGINES)}")
        self.buffer = buffer
        self.metric: str = metric
        self.device = torch.device(device)
        self.d = int(buffer.act_dim)
        if buffer.data.dtype != torch.float32 or not buffer.data.is_contiguous() \
                or buffer.data.device.type != "cpu":
            raise ValueError("the action buffer must hold a contiguous float32 CPU tensor")
        lib = None
        if backend == "auto":
            backend = "native" if self.device.type == "cpu" else "torch"
            if backend == "native" and self.d <= _MAX_NATIVE_DIM:
                try:
                    lib = load_native()
                except native.CompilerNotFound as e:
                    _notice_no_compiler(e)
                    backend = "scipy"
        if backend == "scipy" and self.device.type != "cpu":
            raise ValueError(f"backend='scipy' runs on the CPU, not {self.device}: use "
                             "backend='torch' (or 'auto') on a GPU")
        if backend == "native":
            if self.device.type != "cpu":
                raise ValueError(f"backend='native' runs on the CPU, not {self.device}: use "
                                 "backend='torch' (or 'auto') on a GPU")
            if self.d > _MAX_NATIVE_DIM:
                raise ValueError(f"backend='native' supports up to {_MAX_NATIVE_DIM} action "
                                 f"dimensions, got {self.d}: pass backend='torch'")
        if self.device.type == "cuda" and self.device.index is None:
            self.device = torch.device("cuda", torch.cuda.current_device())
        self.backend: str = backend
        if engine == "auto":
            engine = "boxes" if self.d <= _BOX_MAX_DIM else "bitmap"
        # which native index answers the searches (None: brute force in torch)
        self.engine: str | None = engine if backend == "native" else None
        self._lib = (lib or load_native()) if backend == "native" else None
        self._tree = _TreeSearch(buffer, metric) if backend == "scipy" else None
        self._box: int | None = None  # the box engine's C object (kbox_new), freed with self
        self._tail = 0  # box engine: inserts since its last snapshot
        self._seen = 0  # buffer.count when the index last caught up
        self._built_count = -1  # buffer.count at the last full (re)build; -1: never
        self._built_size = 0
        # the buffer's copy on a GPU, which the torch backend searches there
        self._mirror = DeviceMirror(buffer, self.device) if self.device.type != "cpu" else None
        self._stats: torch.Tensor | None = None  # native work counters, see search_stats()
        self._test_flags = 0  # 1: start from a far too tight bound (tests the safety net)
        self.sync()

    # ----------------------------------------------------------------------------- upkeep
    def rebuild(self) -> None:
        """Rebuilds all index state from the buffer (needed after buffer.load_state_dict)."""
        self._built_count = -1
        if self._mirror is not None:
            self._mirror.reset()
        if self._tree is not None:
            self._tree.tree = None
        self.sync()

    def sync(self) -> None:
        """Catches up with the buffer's inserts since the last call (O(d) per insert)."""
        buf = self.buffer
        if buf.count < self._seen:  # the buffer was reset or reloaded: start over
            self._built_count = -1
        new = buf.count - self._seen
        if self._tree is not None:
            self._tree.sync()
            self._seen = buf.count
            return
        if self.backend == "torch":
            if self._mirror is not None:
                self._mirror.sync()
            self._seen = buf.count
            return
        if self.engine == "boxes":
            self._sync_boxes(new)
            return
        due = buf.count - self._built_count >= max(self._built_size, _MIN_REBUILD)
        if self._built_count < 0 or (due and buf.size > 0):
            self._build_native()
            return
        if new > 0:
            new = min(new, buf.capacity)
            start = (buf.ptr - new) % buf.capacity  # the first of buf.slots_since(seen)
            bad = self._lib.knn_update(ctypes.byref(self._struct), buf.data.data_ptr(), start,
                                       new)
            self._seen = buf.count
            if bad:
                self._refuse_nonfinite()

    def _refuse_nonfinite(self) -> NoReturn:
        """The native index saw NaN/inf actions: it must be rebuilt before the next search."""
        self._built_count = -1
        raise ValueError("the action buffer holds NaN or inf actions: check what is added "
                         "to it")

    def _sync_boxes(self, new: int) -> None:
        """Box engine: new actions join the tail; a fresh snapshot when the tail is full (or
        holds more than a quarter of the buffer, whose boxes it would loosen)."""
        buf = self.buffer
        limit = min(_BOX_TAIL, max(_BOX_SUPER, buf.size // 4))
        if self._built_count < 0 or new >= buf.capacity or self._tail + new > limit:
            self._build_boxes()
        elif new > 0:
            start = (buf.ptr - new) % buf.capacity
            bad = self._lib.kbox_update(self._box, buf.data.data_ptr(), start, new)
            self._seen = buf.count
            self._tail += new
            if bad < 0:  # the tail is full after all: snapshot
                self._build_boxes()
            elif bad:
                self._refuse_nonfinite()

    def _build_boxes(self) -> None:
        """Box engine: a snapshot of the whole buffer in k-d order (0.06-0.3 s at n = 2e5)."""
        buf = self.buffer
        if self._box is None:
            box = self._lib.kbox_new(buf.capacity, self.d, _BOX_TAIL)
            if not box:
                raise MemoryError("not enough memory for the k-NN index of the action buffer")
            self._box = box
            weakref.finalize(self, self._lib.kbox_free, box)
        bad = self._lib.kbox_build(self._box, buf.data.data_ptr(), buf.size)
        self._seen = self._built_count = buf.count
        self._built_size = buf.size
        self._tail = 0
        if bad:
            self._refuse_nonfinite()

    def _build_native(self) -> None:
        """Chooses the boundaries from a sample of the buffer and encodes every slot."""
        buf = self.buffer
        n, d = buf.size, self.d
        nbmax = _boundaries_per_dim(d)
        chunk = self._lib.knn_chunk_size()
        words = -(-buf.capacity // chunk) * d * nbmax * (chunk // 64)
        if getattr(self, "_bits", None) is None or self._bits.numel() != words:
            self._bits = torch.zeros(words, dtype=torch.int64)
            self._codes = torch.zeros(buf.capacity, d, dtype=torch.uint8)
            # l1/l2: a copy of the data by dimension, for vectorised exact distances
            self._soa = None if self.metric == "linf" else torch.zeros(
                -(-buf.capacity // chunk) * d * chunk)
        else:
            self._bits.zero_()
            self._codes.zero_()
        bounds = torch.full((d, nbmax), float("inf"))
        sel = torch.zeros(d, nbmax)
        nb = torch.zeros(d, dtype=torch.int32)
        if n > 0:
            m = min(n, _BOUNDARY_SAMPLE)
            rows = (torch.arange(m, dtype=torch.int64) * n) // m
            columns = buf.data[rows].t().contiguous().sort(dim=1).values  # [d, m], sorted
            for j in range(d):
                col = columns[j]
                b = _choose_boundaries(col, nbmax)
                nb[j] = b.numel()
                bounds[j, :b.numel()] = b
                ge = m - torch.searchsorted(col, b, right=False)
                sel[j, :b.numel()] = ge.float() / m  # share of points with a_j >= b
        # the strided sample that gives each search its first bound on the k-th distance
        m = min(_SAMPLE_SIZE, n // 16) // 16 * 16
        self._sample = torch.zeros(d, max(m, 1))
        self._bounds, self._sel, self._nb = bounds, sel, nb
        self._struct = _IndexStruct(
            capacity=buf.capacity, d=d, nbmax=nbmax, bounds=bounds.data_ptr(),
            nb=nb.data_ptr(), sel=sel.data_ptr(), bits=self._bits.data_ptr(),
            codes=self._codes.data_ptr(), m=m, sample_n=n, sample=self._sample.data_ptr(),
            soa=None if self._soa is None else self._soa.data_ptr())
        bad = self._lib.knn_build(ctypes.byref(self._struct), buf.data.data_ptr(), n,
                                  torch.get_num_threads())
        self._built_count = buf.count
        self._built_size = n
        self._seen = buf.count
        if bad:
            self._refuse_nonfinite()

    def search_stats(self, reset: bool = False) -> dict[str, int]:
        """Work counters of the native searches since the stats were last reset.

        chunks: (query, 4096-slot chunk) pairs filtered; terms: bitmap passes over a chunk;
        candidates: exact distance checks; pushes: top-k insertions; term_builds: filter
        (re)builds; fallbacks: unpruned rescans (always 0 unless something is wrong);
        refilters: chunks filtered again mid-way with a tighter bound. The first call starts
        counting.
        """
        if self._lib is None:
            return {}
        if self._stats is None or reset:
            self._stats = torch.zeros(self._lib.knn_stats_size(), dtype=torch.int64)
        if self.engine == "boxes":
            names: tuple[str, ...] = ("superblocks", "blocks", "candidates", "pushes")
        else:
            names = ("chunks", "terms", "candidates", "pushes", "term_builds", "fallbacks",
                     "refilters")
        return dict(zip(names, self._stats.tolist()))

    # ----------------------------------------------------------------------------- search
    def search(self, queries: torch.Tensor, k: int) -> KNNResult:
        """Exact k nearest buffer actions of queries [B, d] (float32 on `device`).

        Returns distances [B, k] float32 ascending and slots [B, k] int64 (on `device`) such
        that buffer.data[slots] are the neighbours; ties ordered by slot.
        """
        _check_k(k, self.buffer.size, k + 1)
        _check_queries(queries, self.d, self.device)
        self.sync()
        n = self.buffer.size
        if self._tree is not None:
            return self._tree.search(queries.contiguous(), k)
        if self.backend == "torch":
            data = self.buffer.actions if self._mirror is None else self._mirror.sync()
            return brute_force_knn(data, queries, k, self.metric)  # type: ignore[arg-type]
        q = queries.contiguous()
        b = q.shape[0]
        dist = torch.empty(b, k, dtype=torch.float32)
        slots = torch.empty(b, k, dtype=torch.int64)
        if b == 0:
            return KNNResult(dist, slots)
        stats = None if self._stats is None else self._stats.data_ptr()
        if self.engine == "boxes":
            status = self._lib.kbox_search(self._box, q.data_ptr(), b, k,
                                           _METRIC_CODE[self.metric], dist.data_ptr(),
                                           slots.data_ptr(), torch.get_num_threads(), stats)
        else:
            status = self._lib.knn_search(
                ctypes.byref(self._struct), self.buffer.data.data_ptr(), n, q.data_ptr(), b, k,
                _METRIC_CODE[self.metric], dist.data_ptr(), slots.data_ptr(),
                torch.get_num_threads(), _QUERY_BLOCK, stats, self._test_flags)
        if status == -1:
            raise MemoryError("the native k-NN search could not allocate its work buffers")
        if status < 0:  # the index held fewer than k live points: a bug, never a result
            raise RuntimeError("the k-NN index lost track of the action buffer: please report")
        if self.metric == "l2":
            dist.sqrt_()  # the kernel ranks by the squared distance
        return KNNResult(dist, slots)

    def gather(self, slots: torch.Tensor) -> torch.Tensor:
        """The buffer's actions at `slots` (e.g. a search's [B, k]) -> [..., d], on `device`
        (from the device copy on a GPU, so neither the slots nor the actions visit the host)."""
        if self._mirror is not None:
            self.sync()
            return self._mirror.data[slots]  # type: ignore[index]
        return self.buffer.data[slots]
