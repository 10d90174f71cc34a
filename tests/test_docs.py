"""The user-facing Markdown points at things that exist: every relative link and image in
README.md, WORKSPACE.md, bench/README.md and docs/ (and the heading an `#anchor` names), and
every `bench/...`, `results/...`, `docs/...` or `tools/...` path they mention (a template with
`<...>` names no file; a glob must match at least one)."""

import glob
import os
import re

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
PATH = re.compile(r"(?<![\w/.<-])(?:bench|results|docs|tools)/[\w./*<>-]*[\w*>/]")


def docs():
    names = ["README.md", "WORKSPACE.md", "bench/README.md"]
    names += sorted(os.path.relpath(p, ROOT)
                    for p in glob.glob(os.path.join(ROOT, "docs", "**", "*.md"), recursive=True))
    return names


def slug(heading):
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def anchors(path):
    with open(path, encoding="utf-8") as f:
        return {slug(m.group(1)) for m in re.finditer(r"^#+ (.+)$", f.read(), re.M)}


def test_the_docs_are_found():
    names = docs()
    assert "docs/setup.md" in names and "docs/recordings/tasks/README.md" in names


def test_every_relative_link_and_image_resolves():
    missing = []
    for name in docs():
        with open(os.path.join(ROOT, name), encoding="utf-8") as f:
            text = f.read()
        here = os.path.dirname(os.path.join(ROOT, name))
        for m in LINK.finditer(text):
            target = m.group(1)
            if re.match(r"[a-z]+:", target):  # http:, https:, mailto:
                continue
            path, _, anchor = target.partition("#")
            full = os.path.normpath(os.path.join(here, path)) if path else os.path.join(ROOT, name)
            if not os.path.exists(full):
                missing.append(f"{name}: {target}")
            elif anchor and full.endswith(".md") and anchor not in anchors(full):
                missing.append(f"{name}: {target} (no such heading)")
    assert not missing, "links that point at nothing:\n" + "\n".join(missing)


def test_every_repository_path_mentioned_exists():
    missing = []
    for name in docs():
        with open(os.path.join(ROOT, name), encoding="utf-8") as f:
            text = f.read()
        for m in PATH.finditer(text):
            path = m.group(0)
            if "<" in path:
                continue
            if not glob.glob(os.path.join(ROOT, path)):
                missing.append(f"{name}: {path}")
    assert not missing, "paths that point at no file:\n" + "\n".join(sorted(set(missing)))
