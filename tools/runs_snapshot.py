r"""Keeps a directory of runs (checkpoints and logs) in a git branch, so that long studies
survive a machine whose ignored files are gone in the next session (ours keep only what git
holds).

  python tools/runs_snapshot.py save                 # runs/ -> branch runs-state (one commit)
  python tools/runs_snapshot.py save --every=900     # the same, every 15 minutes, until killed
  python tools/runs_snapshot.py restore              # branch runs-state -> runs/ (an empty one)
  python tools/runs_snapshot.py list                 # what the branch holds, per run

`save` writes one parentless commit and moves the branch to it, so the branch never grows a
history: a file that did not change is the same blob, a checkpoint that did replaces the old
one, and the old blobs are pruned once unreachable for an hour. It keeps what a run needs to
resume exactly and what a study reads (checkpoint.pt, config.json, meta.json, metrics.jsonl,
evals.jsonl, summary.json, stdout.log, ...); it leaves out the recordings (`*.rrd`, `mcap/`,
TensorBoard's event files), the previous checkpoint and lock files. A resumed run tolerates
the missing recordings: its sinks only delete segments and episodes written after the
checkpoint, and write new ones from there.

Consistency with a run that is writing meanwhile: every checkpoint is hashed before any log
file, and logs only grow between checkpoints, so each log holds at least the rows up to its
checkpoint's position, which is where the binary cuts it back to on resume.
"""

from __future__ import annotations

import argparse
import collections
import os
import subprocess
import sys
import tempfile
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BRANCH = "runs-state"
SKIP_SUFFIXES = (".rrd", ".mcap", ".lock", ".prev.pt", ".tmp")
SKIP_DIRS = {"mcap", "tensorboard", "wandb", "__pycache__"}


def git(*args: str, env: dict | None = None, stdin: str | None = None) -> str:
    out = subprocess.run(["git", "-C", REPO, *args], input=stdin, capture_output=True,
                         text=True, env={**os.environ, **(env or {})})
    if out.returncode != 0:
        raise SystemExit(f"runs_snapshot: git {args[0]} failed: {out.stderr.strip()}")
    return out.stdout


def kept_files(root: str) -> list[str]:
    """Paths under `root` (relative) that a snapshot keeps; checkpoints first (see above)."""
    files = []
    for top, dirs, names in os.walk(root):
        dirs[:] = sorted(d for d in dirs if d not in SKIP_DIRS and not d.startswith("."))
        for name in sorted(names):
            if name.startswith(".") or name.endswith(SKIP_SUFFIXES):
                continue
            files.append(os.path.relpath(os.path.join(top, name), root))
    return sorted(files, key=lambda p: (os.path.basename(p) != "checkpoint.pt", p))


def save(root: str, branch: str) -> str:
    files = kept_files(root)
    if not files:
        raise SystemExit(f"runs_snapshot: nothing to save under {root}")
    # One blob per file, checkpoints first; -w writes them fast (level 1: checkpoints are
    # float buffers that zlib hardly shrinks).
    shas = git("-c", "core.looseCompression=1", "hash-object", "-w", "--stdin-paths",
               stdin="".join(os.path.join(root, p) + "\n" for p in files)).split()
    with tempfile.TemporaryDirectory() as tmp:
        env = {"GIT_INDEX_FILE": os.path.join(tmp, "index")}
        git("update-index", "--add", "--index-info", env=env,
            stdin="".join(f"100644 {s}\t{p}\n" for s, p in zip(shas, files)))
        tree = git("write-tree", env=env).strip()
    message = f"runs snapshot of {os.path.abspath(root)}: {len(files)} files, {time.ctime()}"
    commit = git("commit-tree", tree, "-m", message).strip()
    git("update-ref", f"refs/heads/{branch}", commit)
    # Earlier snapshots' blobs are unreachable now; an hour's grace leaves any other git
    # command's fresh objects alone.
    git("prune", "--expire=1.hour.ago")
    size = sum(os.path.getsize(os.path.join(root, p)) for p in files)
    print(f"saved {len(files)} files ({size / 2**20:.0f} MiB) of {root} to {branch} "
          f"({commit[:8]})", flush=True)
    return commit


def restore(root: str, branch: str, force: bool) -> None:
    if git("branch", "--list", branch).strip() == "":
        raise SystemExit(f"runs_snapshot: no branch {branch}: nothing was saved yet")
    if os.path.isdir(root) and os.listdir(root) and not force:
        raise SystemExit(f"runs_snapshot: {root} is not empty: restore into an empty "
                         "directory, or pass --force to overwrite the files the branch holds")
    os.makedirs(root, exist_ok=True)
    archive = subprocess.run(["git", "-C", REPO, "archive", branch], capture_output=True)
    if archive.returncode != 0:
        raise SystemExit(f"runs_snapshot: git archive failed: {archive.stderr.decode()}")
    subprocess.run(["tar", "-x", "-C", root], input=archive.stdout, check=True)
    print(f"restored {branch} into {root}: "
          f"{git('log', '-1', '--format=%s', branch).strip()}")


def list_runs(branch: str) -> None:
    per_run = collections.defaultdict(list)
    for line in git("ls-tree", "-r", "--long", branch).splitlines():
        meta, path = line.split("\t", 1)
        per_run[os.path.dirname(path)].append((os.path.basename(path), int(meta.split()[3])))
    for run, files in sorted(per_run.items()):
        names = {n for n, _ in files}
        state = ("finished" if "summary.json" in names else
                 "checkpointed" if "checkpoint.pt" in names else "no checkpoint")
        print(f"{run or '.'}: {state}, {sum(s for _, s in files) / 2**20:.1f} MiB")


def main(argv: list[str] | None = None) -> int:
    global REPO
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("command", choices=("save", "restore", "list"))
    parser.add_argument("--root", default=os.path.join(REPO, "runs"))
    parser.add_argument("--branch", default=BRANCH)
    parser.add_argument("--repo", default=REPO, help="the git repository that holds the branch")
    parser.add_argument("--every", type=float, default=0.0,
                        help="save: seconds between snapshots, repeated until killed")
    parser.add_argument("--force", action="store_true", help="restore into a non-empty root")
    args = parser.parse_args(argv)
    args.root = os.path.abspath(args.root)
    REPO = os.path.abspath(args.repo)
    if args.command == "save":
        if args.every <= 0:
            save(args.root, args.branch)
            return 0
        while True:  # a checkpoint renamed mid-save fails one round, not the loop
            try:
                save(args.root, args.branch)
            except SystemExit as e:
                print(e, "(retrying next round)", file=sys.stderr, flush=True)
            time.sleep(args.every)
    if args.command == "restore":
        restore(args.root, args.branch, args.force)
    else:
        list_runs(args.branch)
    return 0


if __name__ == "__main__":
    sys.exit(main())
