"""Without a C compiler: the default IRA trains (scipy retrieval, one notice line), the native
update says which switch does without it, and a cached build is used; the cache is only
trusted where nobody else can write (issue 14, item 9)."""

import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from ira import native, retrieval
from ira.buffers import ActionBuffer
from ira.retrieval import KNNIndex, brute_force_knn

from .helpers import ROOT, flag_overrides, run_binary


def no_gcc_env(tmp_path, cache=None):
    """PATH without gcc, and a cache directory of its own (empty unless given)."""
    (tmp_path / "bin").mkdir(exist_ok=True)
    return {"PATH": str(tmp_path / "bin"), "XDG_CACHE_HOME": str(cache or tmp_path / "cache")}


def test_the_default_ira_trains_without_a_compiler(tmp_path):
    p = run_binary(["--config=configs/cartpole_balance.py", f"--workdir={tmp_path / 'run'}",
                    "--config.logging.rerun.enabled=False", *flag_overrides(num_steps=200)],
                   env=no_gcc_env(tmp_path))
    assert p.returncode == 0, p.stderr[-2000:]
    notices = [ln for ln in p.stderr.splitlines() if ln.startswith("notice:")]
    assert len(notices) == 2, p.stderr[-2000:]  # one for the update, one for the search
    update, search = notices
    assert "gcc was not found" in update and "the update runs in PyTorch" in update
    assert "--config.agent.backend=torch" in update
    assert "gcc was not found" in search and "scipy" in search
    assert "--config.ira.retrieval_backend=scipy" in search
    assert "(PyTorch update, fp32)" in p.stderr
    assert (tmp_path / "run" / "summary.json").exists()
    assert not list((tmp_path / "cache" / "ira").glob("*.so"))  # nothing was compiled


def test_the_native_update_without_a_compiler_names_the_switch(tmp_path):
    p = run_binary(["--config=configs/cartpole_balance.py:td3", f"--workdir={tmp_path / 'r'}",
                    "--config.agent.backend=native", *flag_overrides()],
                   env=no_gcc_env(tmp_path))
    assert p.returncode == 2
    lines = [ln for ln in p.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: gcc was not found"), p.stderr
    assert "--config.agent.backend=torch" in lines[0]


def test_a_cached_build_is_used_without_a_compiler(tmp_path):
    script = ("import torch; from ira.buffers import ActionBuffer; "
              "from ira.retrieval import KNNIndex; b = ActionBuffer(100, 3); "
              "b.add(torch.rand(100, 3)); print(KNNIndex(b).backend)")

    def run(env):
        p = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True,
                           text=True, env={**os.environ, "PYTHONPATH": ROOT, **env}, timeout=300)
        assert p.returncode == 0, p.stderr
        return p.stdout.strip(), p.stderr

    built = Path(retrieval.load_native()._name)  # this machine's build (made with gcc)
    cache = tmp_path / "cache"
    (cache / "ira").mkdir(parents=True)
    shutil.copy(built, cache / "ira" / built.name)  # the key holds no compiler version
    out, err = run(no_gcc_env(tmp_path, cache))
    assert out == "native" and "notice" not in err  # the cached build, no gcc needed
    out, err = run(no_gcc_env(tmp_path, tmp_path / "empty"))
    assert out == "scipy" and err.count("notice:") == 1


def test_a_shared_temp_cache_is_not_trusted(tmp_path, monkeypatch):
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    monkeypatch.setenv("HOME", "")
    monkeypatch.setattr(native.tempfile, "tempdir", str(tmp_path))
    monkeypatch.setattr(native, "_private", None)
    shared = tmp_path / f"ira-cache-{os.getuid()}"
    shared.mkdir(mode=0o777)
    shared.chmod(0o777)  # writable by anyone: a library there could be planted
    path = native.cache_dir()
    assert path != shared and path.parent == tmp_path
    assert stat.S_IMODE(path.stat().st_mode) & 0o077 == 0
    shared.chmod(0o700)  # ours alone: used
    assert native.cache_dir() == shared


def test_a_planted_library_is_not_loaded(tmp_path, monkeypatch):
    """A cached file that others could have written is rebuilt elsewhere, not loaded."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setattr(native, "_loaded", {})
    monkeypatch.setattr(native, "_private", None)
    source = tmp_path / "k.c"
    source.write_text("int k_abi_version(void) { return 3; }\n")
    lib = native.load(source, "k", 3, "test kernel", "--nothing")
    built = next((tmp_path / "ira").glob("k-*.so"))
    assert lib.k_abi_version() == 3
    built.unlink()  # a new file: overwriting the loaded one in place would SIGBUS at exit
    built.write_bytes(b"planted")  # not a library: loading it would fail
    built.chmod(0o666)
    monkeypatch.setattr(native, "_loaded", {})
    lib = native.load(source, "k", 3, "test kernel", "--nothing")
    assert lib.k_abi_version() == 3
    assert native._private is not None and list(native._private.glob("k-*.so"))


@pytest.mark.parametrize("metric", retrieval.METRICS)
def test_the_scipy_engine_is_exact_through_inserts_and_snapshots(metric):
    """Bit for bit what brute force returns, ties included (saturated and grid actions
    tie often), while actions are added one at a time and in bulk (past a snapshot)."""
    g = torch.Generator().manual_seed(1)
    for d in (1, 3, 6):
        buf = ActionBuffer(3000, d)
        index = KNNIndex(buf, metric=metric, backend="scipy")
        for step in range(5):
            a = torch.rand(1700, d, generator=g) * 2 - 1
            if step % 3 == 0:
                a = a.sign()  # saturated
            elif step % 3 == 1:
                a = (a * 4).round() / 4  # a grid
            buf.add(a)
            for _ in range(2):
                q = torch.rand(40, d, generator=g) * 2 - 1
                res, ref = index.search(q, 7), brute_force_knn(buf.actions, q, 7, metric)
                assert torch.equal(res.slots, ref.slots) and torch.equal(res.distances,
                                                                          ref.distances)
                for _ in range(300):
                    buf.add(torch.rand(1, d, generator=g) * 2 - 1)
        index.rebuild()
        q = torch.rand(5, d, generator=g)
        assert torch.equal(index.search(q, 3).slots, brute_force_knn(buf.actions, q, 3,
                                                                     metric).slots)


def test_the_notice_and_the_readme_state_the_same_slowdown(capsys):
    """The no-compiler notice and README's "A C compiler" paragraph quote one measurement
    (bench/archive/retrieval/scipy_fallback.log)."""
    import re

    retrieval._notice_no_compiler(native.CompilerNotFound("no C compiler found: x"))
    notice = capsys.readouterr().err
    (claim,) = re.findall(r"~\d+-\d+x", notice)
    with open(os.path.join(ROOT, "README.md"), encoding="utf-8") as f:
        readme = f.read()
    paragraph = readme[readme.index("**A C compiler**"):][:600]
    assert f"{claim} slower per search" in paragraph.replace("\n", " ")
