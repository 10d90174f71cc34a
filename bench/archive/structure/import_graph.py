r"""The structure of `ira/` at two commits (issue 41's "Show" items): the import graph, the
files each algorithm touches, and repeated blocks. Reads the sources with `git show` and
parses them with `ast`: nothing is imported or run.

  python bench/archive/structure/import_graph.py f6989e6 HEAD \
      > bench/archive/structure/import_graph.log

Import graph: a node per module of `ira/` (`ira.sinks.mcap_sink`, ...; the root package
`ira`, which only sets environment variables, is left out as a target). An edge A -> B for
every `import`/`from ... import` of B in A (relative imports resolved; `from ira import x`
is an edge to the module `ira.x` where there is one), split into module-level edges (run
when A is imported), lazy ones (inside a function: run when it is called) and type-only
ones (under `if TYPE_CHECKING:`, never run; left out of the graph). A module's level is the
longest chain of module-level imports below it (0: imports no module of ira/); depth is
the highest level. Circles: strongly connected components of the runtime graph
(module-level and lazy edges) with more than one module. An import points up when it is
lazy and its target's level is at least the importer's: a dependency hidden in a function
because at module level it would close a circle or reach above the importer.

Algorithms: per algorithm name, the files of ira/ that mention it as a word (any case;
comments and docstrings included; not for `td3` and `ira`, which name the family and the
package) and the dispatch sites: comparisons with the name as a string (`x == "peer"`,
`x in ("sac", "mbpo")`) and `isinstance(..., <its learner class>)`. (`ira`'s one site at both
commits is no dispatch: mcap_sink's `"ira" in _CACHE`.)

Repeated blocks: string literals equal to a metric key (every key `ira/metric_keys.py`
defines at the newer commit; that module itself not counted), dict displays with two or
more such keys (a metrics dict spelt out), and windows of 6 consecutive code lines
(stripped, without blank and comment lines) that occur more than once in ira/.
"""

from __future__ import annotations

import ast
import collections
import re
import subprocess
import sys

ROOT = subprocess.run(["git", "rev-parse", "--show-toplevel"], capture_output=True, text=True,
                      check=True).stdout.strip()
CLASSES = {"alh": "ALHAgent", "sac": "SACAgent", "ppo": "PPOAgent", "mbpo": "MBPOAgent"}
WINDOW = 6


def git(*args: str) -> str:
    return subprocess.run(["git", "-C", ROOT, *args], capture_output=True, text=True,
                          check=True).stdout


def sources(commit: str) -> dict[str, str]:
    """Module name -> source of every .py file under ira/ at `commit`."""
    out = {}
    for path in git("ls-tree", "-r", "--name-only", commit, "ira/").split():
        if path.endswith(".py"):
            name = path[:-3].replace("/", ".")
            name = name[: -len(".__init__")] if name.endswith(".__init__") else name
            out[name] = git("show", f"{commit}:{path}")
    return out


def _is_package(name: str, mods: dict[str, str]) -> bool:
    return any(m.startswith(name + ".") for m in mods)


def imports(name: str, tree: ast.AST, mods: dict[str, str]) -> list[tuple[str, str]]:
    """(target module, kind) for each import of an ira module in `tree`; kind: module,
    lazy or typing."""
    package = name if _is_package(name, mods) else name.rpartition(".")[0]
    found: list[tuple[str, str]] = []

    def target(dotted: str) -> str | None:
        while dotted and dotted not in mods:
            dotted = dotted.rpartition(".")[0]
        return dotted if dotted and dotted != "ira" else None

    def visit(node: ast.AST, kind: str) -> None:
        for child in ast.iter_child_nodes(node):
            k = kind
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                k = "lazy" if kind == "module" else kind
            elif isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                for sub in child.body:
                    visit(ast.Module(body=[sub], type_ignores=[]), "typing")
                for sub in child.orelse:
                    visit(ast.Module(body=[sub], type_ignores=[]), kind)
                continue
            targets: list[str | None] = []
            if isinstance(child, ast.Import):
                targets = [target(a.name) for a in child.names if a.name.startswith("ira")]
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    parts = package.split(".")
                    parts = parts[: len(parts) - (child.level - 1)]
                    base = ".".join(parts + ([child.module] if child.module else []))
                if base == "ira" or base.startswith("ira."):
                    for a in child.names:
                        sub = f"{base}.{a.name}"
                        targets.append(sub if sub in mods else target(base))
            for t in targets:
                if t is not None and t != name:
                    found.append((t, k))
            visit(child, k)

    visit(tree, "module")
    return found


def sccs(nodes: list[str], edges: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def strong(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            out.append(sorted(comp))

    sys.setrecursionlimit(10_000)
    for v in nodes:
        if v not in index:
            strong(v)
    return out


def levels(nodes: list[str], edges: dict[str, set[str]]) -> tuple[dict[str, int], dict]:
    """Each module's longest chain of edges below it (over the components if there are
    circles), and the chain itself."""
    comp_of = {v: i for i, comp in enumerate(sccs(nodes, edges)) for v in comp}
    memo: dict[str, tuple[int, list[str]]] = {}

    def longest(v: str, seen: frozenset) -> tuple[int, list[str]]:
        if v in memo:
            return memo[v]
        best = (0, [v])
        for w in sorted(edges.get(v, ())):
            if w in seen:
                continue
            n, chain = longest(w, seen | {w})
            step = 0 if comp_of[w] == comp_of[v] else 1
            if n + step > best[0]:
                best = (n + step, [v, *chain])
        memo[v] = best
        return best

    result = {v: longest(v, frozenset([v])) for v in nodes}
    return {v: r[0] for v, r in result.items()}, {v: r[1] for v, r in result.items()}


def docstring_lines(tree: ast.AST) -> set[int]:
    lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(
                    getattr(body[0], "value", None), ast.Constant) and isinstance(
                    body[0].value.value, str):
                lines.update(range(body[0].lineno, body[0].end_lineno + 1))
    return lines


def metric_keys(commit: str) -> set[str]:
    tree = ast.parse(git("show", f"{commit}:ira/metric_keys.py"))
    return {n.value.value for n in tree.body if isinstance(n, ast.Assign)
            and isinstance(n.value, ast.Constant) and isinstance(n.value.value, str)
            and "/" in n.value.value}


def report(commit: str, keys: set[str]) -> None:
    mods = sources(commit)
    trees = {m: ast.parse(s) for m, s in mods.items()}
    nodes = sorted(mods)
    module_edges: dict[str, set[str]] = collections.defaultdict(set)
    runtime_edges: dict[str, set[str]] = collections.defaultdict(set)
    lazy: list[tuple[str, str]] = []
    typing_only = 0
    for m in nodes:
        for t, kind in imports(m, trees[m], mods):
            if kind == "typing":
                typing_only += 1
                continue
            runtime_edges[m].add(t)
            if kind == "module":
                module_edges[m].add(t)
            else:
                lazy.append((m, t))
    lazy_pairs = sorted({(a, b) for a, b in lazy if b not in module_edges[a]})
    level, chain = levels(nodes, module_edges)
    depth = max(level.values())
    deepest = max(nodes, key=lambda v: (level[v], v))
    n_module = sum(len(v) for v in module_edges.values())
    print(f"## {commit} ({git('rev-parse', '--short', commit).strip()}): "
          f"{git('log', '-1', '--format=%s', commit).strip()[:80]}")
    print(f"modules: {len(nodes)}; import edges: {n_module} module-level, {len(lazy_pairs)} "
          f"lazy only (inside functions), {typing_only} type-only (not counted)")
    print(f"depth (longest chain of module-level imports): {depth}: {' -> '.join(chain[deepest])}")
    print("levels: " + "; ".join(
        f"{lv}: {' '.join(v.removeprefix('ira.') for v in nodes if level[v] == lv)}"
        for lv in range(depth + 1)))
    circles = [c for c in sccs(nodes, runtime_edges) if len(c) > 1]
    mcircles = [c for c in sccs(nodes, module_edges) if len(c) > 1]
    print(f"circles at module level: {len(mcircles)}" + "".join(
        f"\n  {' <-> '.join(c)}" for c in mcircles))
    print(f"circles with the lazy imports: {len(circles)}" + "".join(
        f"\n  {' <-> '.join(c)}" for c in circles))
    up = [(a, b) for a, b in lazy_pairs if level[b] >= level[a]]
    from_main = sum(a == "ira.main" for a, _ in up)
    print(f"imports pointing up (lazy, target's level >= the importer's): {len(up)}, "
          f"{from_main} of them from ira.main (the entry point imports inside main()), "
          f"{len(up) - from_main} elsewhere" + "".join(
              f"\n  {a} (level {level[a]}) -> {b} (level {level[b]})" for a, b in up))
    print(f"lazy imports pointing down (deferred for a heavy dependency or start-up time): "
          f"{len(lazy_pairs) - len(up)}")

    # ---- the algorithms
    from_registry = ast.parse(mods["ira.algorithms"]) if "ira.algorithms" in mods else None
    names = ["td3", "ddpg", "ira", "ira_nogag", "ira_ddpg", "nntd3", "peer", "alh", "sac",
             "ppo", "mbpo"]
    if from_registry is None:
        print("(no ira/algorithms.py at this commit)")
    print("algorithms: files of ira/ that mention the name | dispatch sites (files)")
    for name in names:
        mention = sorted(m for m, s in mods.items()
                         if re.search(rf"\b{name}\b", s, flags=re.IGNORECASE))
        sites: collections.Counter = collections.Counter()
        for m, tree in trees.items():
            for node in ast.walk(tree):
                if isinstance(node, ast.Compare):
                    parts = [node.left, *node.comparators]
                    consts = []
                    for p in parts:
                        if isinstance(p, (ast.Tuple, ast.List, ast.Set)):
                            consts += [e for e in p.elts if isinstance(e, ast.Constant)]
                        elif isinstance(p, ast.Constant):
                            consts.append(p)
                    if any(c.value == name for c in consts):
                        sites[m] += 1
                elif (isinstance(node, ast.Call) and getattr(node.func, "id", "") == "isinstance"
                      and name in CLASSES and len(node.args) == 2
                      and CLASSES[name] in ast.unparse(node.args[1])):
                    sites[m] += 1
        files = "" if name in ("td3", "ira") else f"{len(mention):2} files"
        where = ", ".join(f"{m.removeprefix('ira.')} {n}" for m, n in sorted(sites.items()))
        print(f"  {name:10} {files:8} | {sum(sites.values()):2} sites ({len(sites)} files)"
              f"{': ' + where if where else ''}")
        if name not in ("td3", "ira"):
            print(f"  {'':10} files: {' '.join(m.removeprefix('ira.') for m in mention)}")

    # ---- repeated blocks
    literal: collections.Counter = collections.Counter()
    dicts: collections.Counter = collections.Counter()
    for m, tree in trees.items():
        if m == "ira.metric_keys":
            continue
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and node.value in keys:
                literal[m] += 1
            if isinstance(node, ast.Dict) and sum(
                    isinstance(k, ast.Constant) and k.value in keys for k in node.keys) >= 2:
                dicts[m] += 1
    print(f"metric keys spelt as string literals outside metric_keys.py: "
          f"{sum(literal.values())} in {len(literal)} files"
          + (": " + ", ".join(f"{m.removeprefix('ira.')} {n}" for m, n in
                              literal.most_common()) if literal else ""))
    print(f"metrics dicts spelt out (a dict display with >= 2 metric-key literals): "
          f"{sum(dicts.values())}" + (": " + ", ".join(
              f"{m.removeprefix('ira.')} {n}" for m, n in dicts.most_common()) if dicts else ""))
    seen: dict[tuple, list[str]] = collections.defaultdict(list)
    for m, src in mods.items():
        skip = docstring_lines(trees[m])
        code = [ln.strip() for i, ln in enumerate(src.splitlines(), 1)
                if i not in skip and ln.strip() and not ln.strip().startswith("#")]
        for i in range(len(code) - WINDOW + 1):
            seen[tuple(code[i:i + WINDOW])].append(m)
    repeated = {w: ms for w, ms in seen.items() if len(ms) > 1}
    per_file: collections.Counter = collections.Counter()
    for ms in repeated.values():
        per_file.update(ms)
    print(f"repeated {WINDOW}-line code windows: {len(repeated)} distinct, "
          f"{sum(len(ms) for ms in repeated.values())} occurrences"
          + (" (by file: " + ", ".join(f"{m.removeprefix('ira.')} {n}"
                                      for m, n in per_file.most_common(8)) + ")"
             if repeated else ""))
    print()


def main() -> None:
    commits = sys.argv[1:] or ["f6989e6", "HEAD"]
    keys = metric_keys(commits[-1])
    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo")
                if ln.startswith("model name")), "?")
    print(f"# python bench/archive/structure/import_graph.py {' '.join(commits)}  "
          f"(static: git show + ast; {cpu})")
    print(f"# metric keys: the {len(keys)} of {commits[-1]}'s ira/metric_keys.py\n")
    for c in commits:
        report(c, keys)


if __name__ == "__main__":
    main()
