"""tools/runs_snapshot.py: runs/ into a git branch and back, without recordings."""

import os
import subprocess

import pytest

from tools import runs_snapshot


def _write(path, data):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "wb") as f:
        f.write(data)


@pytest.fixture
def repo(tmp_path):
    path = tmp_path / "repo"
    subprocess.run(["git", "init", "-q", str(path)], check=True)
    for key, value in (("user.name", "t"), ("user.email", "t@t")):
        subprocess.run(["git", "-C", str(path), "config", key, value], check=True)
    return str(path)


def test_save_list_restore(repo, tmp_path, capsys):
    runs = tmp_path / "runs"
    run = runs / "cheetah-run" / "td3" / "seed0"
    kept = {"checkpoint.pt": os.urandom(5000), "metrics.jsonl": b'{"step": 1}\n',
            "config.json": b"{}", "summary.json": b"{}"}
    dropped = {"checkpoint.prev.pt": b"old", "recording-0000.rrd": b"rrd",
               "mcap/eval-000005000-00.mcap": b"mcap", ".lock": b""}
    for name, data in {**kept, **dropped}.items():
        _write(str(run / name), data)
    _write(str(runs / "queue.log"), b"log\n")
    assert runs_snapshot.kept_files(str(runs))[0].endswith("checkpoint.pt")  # hashed first

    args = ["--repo", repo, "--root", str(runs)]
    assert runs_snapshot.main(["save", *args]) == 0
    first = subprocess.run(["git", "-C", repo, "rev-parse", "runs-state"], check=True,
                           capture_output=True, text=True).stdout.strip()
    _write(str(run / "checkpoint.pt"), os.urandom(5000))
    runs_snapshot.main(["save", *args])
    # A new snapshot replaces the branch: no history grows.
    parents = subprocess.run(["git", "-C", repo, "rev-list", "--count", "runs-state"],
                             check=True, capture_output=True, text=True).stdout.strip()
    assert parents == "1"
    assert first != subprocess.run(["git", "-C", repo, "rev-parse", "runs-state"],
                                   check=True, capture_output=True, text=True).stdout.strip()
    runs_snapshot.main(["list", "--repo", repo])
    assert "cheetah-run/td3/seed0: finished" in capsys.readouterr().out

    back = tmp_path / "back"
    runs_snapshot.main(["restore", "--repo", repo, "--root", str(back)])
    got = back / "cheetah-run" / "td3" / "seed0"
    for name in kept:
        expected = (run / name).read_bytes()
        assert (got / name).read_bytes() == expected, name
    for name in dropped:
        assert not (got / name).exists(), name
    assert (back / "queue.log").read_bytes() == b"log\n"
    with pytest.raises(SystemExit, match="not empty"):
        runs_snapshot.main(["restore", "--repo", repo, "--root", str(back)])


def test_restore_without_branch(repo, tmp_path):
    with pytest.raises(SystemExit, match="nothing was saved"):
        runs_snapshot.main(["restore", "--repo", repo, "--root", str(tmp_path / "r")])
