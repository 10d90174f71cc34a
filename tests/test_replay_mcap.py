"""tools/replay_mcap.py end to end on the tiny run's MCAP files, a truncated one included."""

import os
import shutil
import subprocess
import sys

import numpy as np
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
    assert status == 0 and out.strip().splitlines()[1].split()[4:8] == ["0", "-", "-", "-"]
    assert "(25 steps readable; at gamma 0.99" in out.strip().splitlines()[1]  # and why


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
    for chunk in RrdReader(out).stream().to_chunks():  # static rows (shapes, styles) too
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows * (
            not chunk.is_static or chunk.entity_path.startswith("/world/"))
    assert rows["/eval/episode_0/reward"] == EPISODE
    assert rows["/eval/episode_0/neighbours/target_q"] == EPISODE
    assert rows.get("/eval/episode_0/camera", 0) == (0 if no_render else 13)
    # The 3D scene comes back from the file's SceneUpdate and FrameTransforms.
    assert "and the 3D scene" in text
    assert rows["/world/cart"] == rows["/world/pole_1"] == EPISODE
    assert rows["/world/focus"] == EPISODE + 1  # the poses and the tracked marker
    assert rows["/world/cart/cart"] == 2 and rows["/world/rail1"] == 2  # pose + shape
    assert "/world/floor" not in rows  # too large to frame (framing.STATIC_MAX_EXTENT)
    # It opens on the episode: no tabs of training curves or probes it would leave empty.
    from .test_sinks import blueprint_rows

    rows = blueprint_rows(out)
    (tabs,) = [c for _, c in rows if c.get("ContainerBlueprint:container_kind") == [1]]
    names = {path.lstrip("/"): c.get("ContainerBlueprint:display_name",
                                     c.get("ViewBlueprint:display_name")) for path, c in rows}
    assert [names[t][0] for t in tabs["ContainerBlueprint:contents"]] == ["Evaluation", "Log"]
    status, _, err = tool(capsys, "rerun", workdir, f"--out={tmp_path}/no/such/ep.rrd")
    assert status == 2 and "no directory" in err


def test_cut_before_the_channels_is_one_line_naming_them(run, capsys, tmp_path):
    """`head -c 489` of an episode file keeps the header and metadata but no channel: the
    commands that need the per-step topics say which are missing (no KeyError)."""
    workdir, _, _ = run
    src = os.path.join(workdir, "mcap", "eval-000000100-00.mcap")
    cut = tmp_path / "eval-000000100-00.mcap"
    cut.write_bytes(open(src, "rb").read()[:489])
    for argv in (["values", str(cut)], ["export", str(cut), f"--out={tmp_path}/c.gif"],
                 ["rerun", str(cut), f"--out={tmp_path}/c.rrd"], ["show", str(cut)]):
        status, out, err = tool(capsys, *argv)
        errors = [ln for ln in err.splitlines() if ln.startswith("error: ")]
        assert status == 2 and len(errors) == 1, (argv, err)
        assert "has no /" in errors[0] and "/reward" in errors[0] and "/q" in errors[0]
        assert "cut short after 489 bytes" in errors[0]
        if argv[0] == "values":
            assert out == ""  # no table header before the error
    status, out, err = tool(capsys, "list", str(cut))
    assert status == 0 and "[TRUNCATED]" in out


def write_json_episode(path, rec, frames=()):
    """An episode file as the sink wrote them before protobuf: JSON messages with
    jsonschema schemas (q1..qE fields, base64 camera data), no 3D scene."""
    import base64
    import io
    import json

    from mcap.writer import Writer
    from PIL import Image

    topics = {"/obs": "ira.Observation", "/action": "ira.Action", "/reward": "ira.Reward",
              "/q": "ira.QValues", "/camera": "foxglove.CompressedImage"}
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=4096)
        w.start(profile="ira")
        w.add_metadata("run", {"config": json.dumps({"agent": {"discount": 0.5}})})
        w.add_metadata("episode", {"step": "7", "frame": "14", "update": "3", "index": "0",
                                   "length": str(rec.length), "frames_per_step": "2",
                                   "frames": str(len(frames))})
        ch = {t: w.register_channel(t, "json", w.register_schema(n, "jsonschema", b"{}"))
              for t, n in topics.items()}
        def put(topic, t, msg):
            ns = t * 20_000_000
            w.add_message(ch[topic], log_time=ns, publish_time=ns, sequence=t,
                          data=json.dumps(msg).encode())

        for t in range(rec.length):
            ns = t * 20_000_000
            if t in frames:
                buf = io.BytesIO()
                Image.fromarray(np.full((8, 8, 3), 40 * t, np.uint8)).save(buf, format="JPEG")
                put("/camera", t, {"timestamp": {"sec": 0, "nsec": ns}, "frame_id": "camera",
                                "data": base64.b64encode(buf.getvalue()).decode(),
                                "format": "jpeg"})
            put("/obs", t, {"t": t, "obs": rec.obs[t].tolist()})
            put("/action", t, {"t": t, "action": rec.action[t].tolist()})
            put("/reward", t, {"t": t, "reward": float(rec.reward[t]), "discount": 1.0,
                            "mc_return": 0.0})
            q = rec.q[t].tolist()
            put("/q", t, {"t": t, "q": q, "min_q": min(q), "q1": q[0], "q2": q[1]})
        w.finish()


def test_old_json_files_still_read(capsys, tmp_path):
    from .test_sinks import fake_record

    rec = fake_record(12)
    path = str(tmp_path / "eval-000000007-00.mcap")
    write_json_episode(path, rec, frames=(0, 6))
    ep = replay_mcap.mcap_sink.read_file(path)
    assert ep.encodings["/obs"] == "json" and ep.truncated is None
    _, back, scene = replay_mcap.mcap_sink.to_record(ep)
    np.testing.assert_array_equal(back.obs, rec.obs)
    np.testing.assert_array_equal(back.q, rec.q)
    assert [t for t, _ in back.images] == [0, 6] and back.images[0][1].shape == (8, 8, 3)
    assert scene is None and back.body_pos is None  # the old files have no 3D
    status, out, _ = tool(capsys, "show", path, "--end=3")
    assert status == 0 and f"{rec.reward[2]:.3f}" in out.splitlines()[4]
    status, out, _ = tool(capsys, "values", path)
    assert status == 0 and "eval-000000007-00.mcap" in out
    status, out, _ = tool(capsys, "rerun", path, f"--out={tmp_path}/old.rrd")
    assert status == 0 and "no 3D scene" in out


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


def test_an_overwritten_file_is_damaged_not_cut_and_values_says_why_no_step_counts(
        run, capsys, tmp_path):
    workdir, _, _ = run
    src = os.path.join(workdir, "mcap", "eval-000000100-00.mcap")
    bad = str(tmp_path / "eval-000000100-00.mcap")
    shutil.copy(src, bad)
    size = os.path.getsize(src)
    with open(bad, "r+b") as f:  # bytes overwritten in the middle, the size unchanged
        f.seek(size // 2)
        f.write(b"\0" * 300)
    status, out, err = tool(capsys, "values", bad)
    assert status == 0
    assert "was damaged at about byte" in err and f"of {size}" in err
    assert "cut short" not in err
    (row,) = out.strip().splitlines()[1:]
    # 25-step episodes: no step is 299 steps (gamma 0.99) before the end
    assert f"of {EPISODE} steps readable; at gamma 0.99 a step's MC return is nearly " \
        "complete only 299 steps before the end" in row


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
