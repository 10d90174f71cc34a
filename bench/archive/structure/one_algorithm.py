r"""Issue 41's "adding an algorithm is one module plus one entry", shown on ALH: the hunks of
the registry commit (d7434c4) that concern one learner, i.e. the diff of moving that
learner from the switchboards (configlib's tables and checks, the loop's factory) to its
entry in ira/algorithms.py, and the places in ira/ that still name it at a given commit.

  python bench/archive/structure/one_algorithm.py alh > bench/archive/structure/alh.diff

Reads git only (git show, git grep); imports nothing of the project.
"""

import argparse
import re
import subprocess

REGISTRY_COMMIT = "d7434c4"


def git(*args: str) -> str:
    return subprocess.run(["git", *args], check=True, capture_output=True, text=True).stdout


def hunks(diff: str):
    """(file header, hunk text) for every hunk of a unified diff."""
    header, hunk = "", []
    for line in diff.splitlines(keepends=True):
        if line.startswith("diff --git"):
            if hunk:
                yield header, "".join(hunk)
            header, hunk = line, []
        elif line.startswith(("---", "+++", "index ", "new file", "deleted file")) and not hunk:
            header += line
        elif line.startswith("@@"):
            if hunk:
                yield header, "".join(hunk)
            hunk = [line]
        elif hunk:
            hunk.append(line)
    if hunk:
        yield header, "".join(hunk)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("name", help="the learner, e.g. alh or sac")
    p.add_argument("--commit", default=REGISTRY_COMMIT)
    a = p.parse_args()
    word = re.compile(rf"\b{re.escape(a.name)}\b|{re.escape(a.name.upper())}", re.I)
    diff = git("show", "--format=", a.commit, "--", "ira")
    print(f"# python bench/archive/structure/one_algorithm.py {a.name}: the hunks of "
          f"{a.commit} (the registry) whose changed lines name {a.name!r}")
    last = None
    for header, hunk in hunks(diff):
        changed = [ln for ln in hunk.splitlines()[1:] if ln[:1] in "+-"]
        if not any(word.search(ln) for ln in changed):
            continue
        if header != last:
            print(header, end="")
            last = header
        print(hunk, end="")
    for commit in (f"{a.commit}~1", "HEAD"):
        short = git("rev-parse", "--short", commit).strip()
        lines = git("grep", "-n", "-I", "-i", "-w", a.name, commit, "--", "ira").splitlines()
        files = sorted({ln.split(":")[1] for ln in lines})
        code = [ln for ln in lines if not ln.split(":", 3)[3].lstrip().startswith("#")]
        print(f"\n# at {commit} ({short}): {a.name!r} in {len(files)} files of ira/, "
              f"{len(code)} lines outside comments: {', '.join(files)}")


if __name__ == "__main__":
    main()
