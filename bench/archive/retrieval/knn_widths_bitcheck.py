r"""Each vector width of the native k-NN kernel gives the same bits as at an earlier commit
(issue 41: ira/_knn.c's float loops written once on a 16-lane vector type, v16, instead of
three times).

  python bench/archive/retrieval/knn_widths_bitcheck.py --base 424edeb \
      > bench/archive/retrieval/knn_widths_bitcheck.log

For each form of the kernel this CPU can run (retrieval.ISA_FORMS: plain C, AVX2, AVX-512;
a build with only that form's flags, retrieval.load_native(arch)) and for this CPU's own
build (-march=native), runs the same searches in this tree and in `git archive BASE` (each
in its own process, with its own kernel builds, one thread) and compares the distances (as
float32 bits), the slots and the work counters (search_stats) case by case. The cases cover
both engines and all three metrics: the box engine with a tail of recent inserts, FIFO
overwrites (dark entries), a tail superblock far from the rest that is visited first with
fewer than k points (the k-th still infinite), ties (grid, corners, saturated data), k from
1 to 64, queries outside the data; the bitmap engine with its sample bound, the dense
(16 at a time) l1/l2 checks, re-filtering, knn_update's re-encoding and the test hook that
forces the unpruned fallback. Prints one line per (form, case) and exits 1 if any differs
(--forms "plain C,AVX2" runs only those).

A form this CPU cannot run (AVX-512 on an AVX2-only AMD EPYC) is compiled from both trees
with its flags and the kernel's (ira/native.py's BASE_FLAGS), and each function's vector
instructions (objdump mnemonics v*, k*) are counted: printed are the functions whose counts
differ. That is evidence, not proof (it does not see the instructions' order or operands);
run this script on an AVX-512 CPU for the proof.
"""

import argparse
import os
import platform
import re
import subprocess
import sys
import tempfile
from collections import Counter

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(
    os.path.abspath(__file__)))))

SNIPPET = r"""
import sys, torch
sys.path.insert(0, sys.argv[1])
from ira import retrieval
from ira.buffers import ActionBuffer
from ira.native_update import cpu_flags
from ira.retrieval import KNNIndex
torch.set_num_threads(1)


def actions(kind, m, d, gen):
    if kind == "uniform":
        return torch.rand(m, d, generator=gen) * 2 - 1
    if kind == "saturated":  # half the coordinates exactly +-1
        base = torch.randint(0, 2, (m, d), generator=gen).float() * 2 - 1
        return (base + 0.1 * torch.randn(m, d, generator=gen)).clamp(-1, 1)
    if kind == "corners":  # exactly +-1 everywhere: massive ties
        return torch.randint(0, 2, (m, d), generator=gen).float() * 2 - 1
    if kind == "grid":  # five values per dimension: duplicates and equal distances
        return torch.randint(-2, 3, (m, d), generator=gen).float() / 2
    if kind == "clustered":
        centres = torch.rand(4, d, generator=gen) * 2 - 1
        pick = centres[torch.randint(0, 4, (m,), generator=gen)]
        return (pick + 0.05 * torch.randn(m, d, generator=gen)).clamp(-1, 1)
    raise AssertionError(kind)


# (engine, data kind, d, metric, capacity, n first, n added after the build, k, flags)
CASES = []
for metric in ("linf", "l1", "l2"):
    CASES += [("boxes", "clustered", 3, metric, 20000, 20000, 900, 10, 0),
              ("boxes", "saturated", 6, metric, 30000, 30000, 1500, 10, 0),
              ("boxes", "grid", 12, metric, 12000, 12000, 300, 64, 0),
              ("boxes", "uniform", 1, metric, 5000, 8000, 200, 1, 0),  # FIFO overwrites
              ("boxes", "far tail", 4, metric, 6000, 5000, 3, 10, 0),
              ("bitmap", "uniform", 17, metric, 30000, 30000, 500, 10, 0),
              ("bitmap", "saturated", 21, metric, 30000, 30000, 0, 10, 0),
              ("bitmap", "corners", 13, metric, 20000, 20000, 0, 5, 0),
              ("bitmap", "clustered", 24, metric, 25000, 30000, 300, 32, 0),
              ("bitmap", "grid", 14, metric, 10000, 10000, 0, 10, 1)]  # forced fallback


def run_case(engine, kind, d, metric, capacity, n0, n1, k, flags, seed):
    gen = torch.Generator().manual_seed(seed)
    data_kind = "clustered" if kind == "far tail" else kind
    buf = ActionBuffer(capacity, d)
    buf.add(actions(data_kind, n0, d, gen))
    index = KNNIndex(buf, metric=metric, engine=engine)
    index._test_flags = flags
    index.search_stats(reset=True)
    if kind == "far tail":  # a few points far from the rest: a superblock of their own
        new = 4.0 + 0.01 * torch.rand(n1, d, generator=gen)
        buf.add(new)
        q = torch.cat([new + 0.001, actions(data_kind, 20, d, gen)])
    else:
        if n1:
            buf.add(actions(data_kind, n1, d, gen))  # the boxes' tail; bitmap updates
        outside = torch.rand(8, d, generator=gen) * 3 - 1.5
        q = torch.cat([actions(data_kind, 40, d, gen), outside])
    res = index.search(q, k)
    return res.distances.view(torch.int32).clone(), res.slots.clone(), index.search_stats()


flags_here = cpu_flags()
forms = {"this CPU's build (-march=native)": None}
forms.update({name: f for name, (f, need) in retrieval.ISA_FORMS.items() if need <= flags_here})
if sys.argv[3]:
    forms = {n: f for n, f in forms.items() if n in sys.argv[3].split(",")}
out = {}
load = retrieval.load_native
for name, arch in forms.items():
    lib = load(arch)
    retrieval.load_native = lambda *a, lib=lib: lib  # what KNNIndex builds on
    for i, case in enumerate(CASES):
        out[(name, case)] = run_case(*case, seed=100 + i)
torch.save(out, sys.argv[2])
"""


def run(tree: str, out: str, forms: str) -> None:
    subprocess.run([sys.executable, "-c", SNIPPET, tree, out, forms], cwd=tree, check=True,
                   env={**os.environ, "OMP_NUM_THREADS": "1"})


def vector_instructions(source: str, flags: list[str], tmp: str) -> dict[str, Counter]:
    """Per function of `source` built with the kernel's flags and `flags`: how often each
    vector instruction (mnemonics v*, k*: the float and mask operations) occurs."""
    from ira.native import BASE_FLAGS
    obj = os.path.join(tmp, "form.o")
    subprocess.run(["gcc", *BASE_FLAGS, *flags, "-fPIC", "-c", source, "-o", obj], check=True)
    text = subprocess.run(["objdump", "-d", "--no-show-raw-insn", obj], check=True,
                          capture_output=True, text=True).stdout
    out: dict[str, Counter] = {}
    cur = None
    for line in text.splitlines():
        m = re.match(r"^[0-9a-f]+ <(\S+)>:", line)
        if m:
            cur = out.setdefault(m.group(1), Counter())
            continue
        m = re.match(r"^\s*[0-9a-f]+:\s+([a-z][a-z0-9]*)", line)
        if m and cur is not None and m.group(1)[0] in "vk":
            cur[m.group(1)] += 1
    return out


def compare_compiled(name: str, flags: list[str], base: str, tmp: str) -> None:
    """A form this CPU cannot run: compiles both trees' kernel with its flags and prints,
    per function, where the counts of vector instructions differ."""
    a = vector_instructions(os.path.join(base, "ira", "_knn.c"), flags, tmp)
    b = vector_instructions(os.path.join(ROOT, "ira", "_knn.c"), flags, tmp)
    print(f"{name} ({' '.join(flags)}): not runnable on this CPU; compiled both trees, "
          f"{len(b)} functions here, {len(a)} at the base")
    for f in sorted(set(a) | set(b)):
        ca, cb = a.get(f, Counter()), b.get(f, Counter())
        if ca != cb:
            diff = ", ".join(f"{k} {ca[k]}->{cb[k]}" for k in sorted(set(ca) | set(cb))
                             if ca[k] != cb[k])
            print(f"  {f}: vector instructions differ: {diff}")
    same = [f for f in sorted(set(a) & set(b)) if a[f] == b[f]]
    print(f"  {len(same)} functions with the same vector instructions, as many of each")


def cpu_model() -> str:
    try:
        text = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        for line in text.splitlines():
            if line.startswith("Model name:"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--base", required=True, help="the commit to compare with")
    p.add_argument("--forms", default="", help="comma-separated form names to run (default: "
                   "all this CPU can run)")
    args = p.parse_args()
    import torch

    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                          capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--", "ira"], cwd=ROOT,
                           capture_output=True, text=True).stdout.strip()
    flags = sorted({f for f in open("/proc/cpuinfo").read().split() if f.startswith("avx")})
    print(f"# python bench/archive/retrieval/knn_widths_bitcheck.py --base {args.base}")
    print(f"# this tree {head}{' (with uncommitted changes in ira/)' if dirty else ''} "
          f"against {args.base}; cpu: {cpu_model()} ({' '.join(flags)})")
    with tempfile.TemporaryDirectory() as tmp:
        base = os.path.join(tmp, "base")
        os.makedirs(base)
        subprocess.run(f"git archive {args.base} | tar -x -C {base}", shell=True, check=True,
                       cwd=ROOT)
        run(base, os.path.join(tmp, "base.pt"), args.forms)
        run(ROOT, os.path.join(tmp, "this.pt"), args.forms)
        a = torch.load(os.path.join(tmp, "base.pt"))
        b = torch.load(os.path.join(tmp, "this.pt"))
        sys.path.insert(0, ROOT)
        from ira.retrieval import ISA_FORMS
        for name, (f, need) in ISA_FORMS.items():
            if not need <= set(flags):
                compare_compiled(name, list(f), base, tmp)
    same = set(a) == set(b)
    for key in a:
        (da, sa, wa), (db, sb, wb) = a[key], b[key]
        ok = torch.equal(da, db) and torch.equal(sa, sb) and wa == wb
        same &= ok
        name, (engine, kind, d, metric, cap, n0, n1, k, fl) = key
        what = f"{engine} {kind} d={d} {metric} n={n0}+{n1} cap={cap} k={k}"
        what += " fallback" if fl else ""
        print(f"{name:34s} {what:52s} {'bit-identical' if ok else 'DIFFERENT'} "
              f"(distances, slots; work {wa})")
    print(f"every width and case bit-identical to {args.base}" if same
          else f"DIFFERENCES against {args.base}")
    sys.exit(0 if same else 1)


if __name__ == "__main__":
    main()
