"""tools/replay_mcap.py end to end on the tiny run's MCAP files, a truncated one included."""

import os
import shutil
import subprocess
import sys

import pytest

from .helpers import ROOT
from .test_sinks import EPISODE, tiny_run

TOOL = os.path.join(ROOT, "tools", "replay_mcap.py")
sys.path.insert(0, os.path.join(ROOT, "tools"))
import replay_mcap  # noqa: E402


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return tiny_run(tmp_path_factory)


def tool(capsys, *argv):
    """Runs the tool in-process; returns (exit status, stdout, stderr)."""
    status = replay_mcap.main(list(argv))
    out = capsys.readouterr()
    return status, out.out, out.err


def test_list_shows_every_episode(run, capsys):
    workdir, capture, no_render = run
    status, out, err = tool(capsys, "list", workdir)
    assert status == 0 and err == ""
    lines = out.strip().splitlines()
    assert lines[0].startswith("run: ") and "seed 0" in lines[0]
    rows = [ln.split() for ln in lines[2:]]
    assert [r[0] for r in rows] == ["eval-000000100-00.mcap", "eval-000000200-00.mcap"]
    for r, (_, rec) in zip(rows, capture.episodes):
        assert float(r[3]) == pytest.approx(rec.total_return, abs=0.01)
        assert r[4] == str(EPISODE)
    assert f"/obs {EPISODE}" in out and f"/neighbours {EPISODE}" in out
    assert ("/camera 13" in lines[2]) != no_render


def test_show_prints_the_step_range(run, capsys):
    workdir, capture, _ = run
    status, out, _ = tool(capsys, "show", workdir, "--episode=200", "--start=3", "--end=7")
    assert status == 0
    table = out.strip().splitlines()[2:]
    assert [int(r.split()[0]) for r in table] == [3, 4, 5, 6]
    rec = capture.episodes[1][1]
    assert f"{rec.reward[3]:.3f}" in table[0] and "opt=" in table[0] and "d0=" in table[0]


def test_values_average_the_steps_with_a_complete_return(run, capsys, tmp_path):
    import json

    import numpy as np

    workdir, capture, _ = run
    out_path = tmp_path / "values.jsonl"
    # gamma 0.5: the last ceil(log 0.05 / log 0.5) = 5 steps of each episode are left out
    status, out, _ = tool(capsys, "values", workdir, "--gamma=0.5", f"--jsonl={out_path}")
    assert status == 0
    rows = [json.loads(x) for x in out_path.read_text().splitlines()]
    assert [r["step"] for r in rows] == [100, 200] and len(out.strip().splitlines()) == 3
    for row, (_, rec) in zip(rows, capture.episodes):
        n = EPISODE - 5
        mc = np.zeros(EPISODE)  # this episode's MC return at gamma 0.5, by hand
        g = 0.0
        for t in reversed(range(EPISODE)):
            g = rec.reward[t] + 0.5 * rec.discount[t] * g
            mc[t] = g
        assert row["head_steps"] == n
        assert row["head_q"] == pytest.approx(rec.q.min(axis=1)[:n].mean(), rel=1e-5)
        assert row["head_mc_return"] == pytest.approx(mc[:n].mean(), rel=1e-5)
    # At the run's own gamma (0.99) no step of a 25-step episode has a complete return.
    status, out, _ = tool(capsys, "values", workdir)
    assert status == 0 and out.strip().splitlines()[1].split()[4:] == ["0", "-", "-", "-"]


def test_export_gif_and_mp4(run, capsys, tmp_path):
    workdir, _, no_render = run
    if no_render:
        pytest.skip(f"rendering is unavailable here: {no_render}")
    from PIL import Image

    gif, mp4 = str(tmp_path / "clip.gif"), str(tmp_path / "clip.mp4")
    assert tool(capsys, "export", workdir, "--episode=100", f"--out={gif}")[0] == 0
    with Image.open(gif) as im:
        assert im.n_frames == 13 and im.size == (320, 240)
    assert tool(capsys, "export", workdir, "--episode=100", f"--out={mp4}")[0] == 0
    assert os.path.getsize(mp4) > 1000
    status, _, err = tool(capsys, "export", workdir, "--episode=200", f"--out={gif}")
    assert status == 2 and "no camera frames" in err  # not a rendered evaluation


def test_relog_into_rrd(run, capsys, tmp_path):
    from rerun.chunk import RrdReader

    workdir, _, no_render = run
    out = str(tmp_path / "ep.rrd")
    status, text, _ = tool(capsys, "rerun", workdir, "--episode=100", f"--out={out}")
    assert status == 0 and "wrote 25 steps" in text
    rows = {}
    for chunk in RrdReader(out).stream().to_chunks():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    assert rows["/eval/episode_0/reward"] == EPISODE
    assert rows["/eval/episode_0/neighbours/target_q"] == EPISODE
    assert rows.get("/eval/episode_0/camera", 0) == (0 if no_render else 13)


def test_truncated_file_recovers_complete_chunks(run, capsys, tmp_path):
    workdir, _, _ = run
    src = os.path.join(workdir, "mcap", "eval-000000100-00.mcap")
    cut = str(tmp_path / "eval-000000100-00.mcap")
    shutil.copy(src, cut)
    with open(cut, "r+b") as f:  # what a SIGKILL mid-write leaves: the tail is missing
        f.truncate(os.path.getsize(src) * 3 // 5)
    status, out, err = tool(capsys, "list", cut)
    assert status == 0 and "[TRUNCATED]" in out
    assert "was cut short" in err and "messages lost: /obs" in err
    recovered = int(out.strip().splitlines()[2].split()[4].split("/")[0])
    assert 0 <= recovered < EPISODE
    status, out, _ = tool(capsys, "show", cut)
    rows = out.strip().splitlines()[2:]  # the steps complete on every topic
    assert status == 0 and len(rows) in (recovered, recovered - 1)


def test_bad_files_are_one_line_errors(tmp_path, capsys):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    text = tmp_path / "notes.mcap"
    text.write_text("hello, not an mcap file\n")
    for path, match in ((tmp_path / "missing", "no such file"), (empty, "is empty"),
                        (text, "not an MCAP file")):
        status, out, err = tool(capsys, "list", str(path))
        lines = err.strip().splitlines()
        assert status == 2 and out == "" and len(lines) == 1, err
        assert lines[0].startswith("error: ") and match in lines[0]
    with pytest.raises(SystemExit) as e:
        replay_mcap.main(["--help"])
    assert e.value.code == 0 and "export" in capsys.readouterr().out
    # And once through a real process: the exit status and the single stderr line.
    p = subprocess.run([sys.executable, TOOL, "show", str(text)], capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "not an MCAP file" in p.stderr
