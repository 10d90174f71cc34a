"""The TensorBoard and W&B sinks (requirements-extras.txt), read back with their own readers:
the same keys and steps as metrics.jsonl / evals.jsonl, across a SIGKILL and a resume."""

import glob
import importlib.util
import json
import os
import random
import struct
import subprocess
import sys
import zlib

import numpy as np
import pytest
import torch

from ira import sinks
from ira.configlib import ConfigError
from ira.sinks import settings

from .helpers import ROOT, flag_overrides, run_binary, tiny_config

EXTRAS = [m for m in ("tensorboard", "wandb") if importlib.util.find_spec(m) is None]
if EXTRAS and os.environ.get("CI"):  # CI installs them (.ci/run): a skip there would hide it
    raise ImportError(f"{', '.join(EXTRAS)} missing: pip install -r requirements-extras.txt")
if EXTRAS:
    pytest.skip(f"{', '.join(EXTRAS)} not installed: pip install -r requirements-extras.txt "
                "-c requirements.lock", allow_module_level=True)

SINKS_ON = ["--config.logging.tensorboard.enabled=True", "--config.logging.wandb.enabled=True",
            "--config.logging.wandb.mode=offline", "--config.logging.rerun.enabled=False"]


def jsonl_rows(workdir):
    rows = []
    for name in ("metrics.jsonl", "evals.jsonl"):
        with open(os.path.join(workdir, name)) as f:
            rows += [json.loads(line) for line in f]
    return rows


def by_key(rows):
    """key -> [(step, value)] in row order, the clock fields left out."""
    out = {}
    for r in rows:
        for k, v in r.items():
            if k not in ("step", "frame", "update", "wall"):
                out.setdefault(k, []).append((r["step"], v))
    return out


def tensorboard_scalars(logdir):
    from tensorboard.backend.event_processing import event_accumulator

    acc = event_accumulator.EventAccumulator(logdir, size_guidance={
        "scalars": 0, "images": 0, "tensors": 0})
    acc.Reload()
    scalars = {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}
    return acc, scalars


def wandb_records(path):
    """The records of a W&B run file (`run-<id>.wandb`): a 7-byte header (":W&B", magic
    0xBEE1, version 0), then 32 KiB blocks of chunks, each with a 7-byte header (crc32 of
    the type byte and the data, length, type: 1 whole, 2 first, 3 middle, 4 last)."""
    from wandb.proto import wandb_internal_pb2

    with open(path, "rb") as f:
        data = f.read()
    assert data[:7] == b":W&B" + struct.pack("<HB", 0xBEE1, 0)
    pos, block, out, pending = 7, 32768, [], b""
    while pos + 7 <= len(data):
        if block - pos % block < 7:  # the block's tail is padding
            pos += block - pos % block
            continue
        crc, length, kind = struct.unpack("<IHB", data[pos:pos + 7])
        if kind == 0:
            break
        chunk = data[pos + 7:pos + 7 + length]
        assert zlib.crc32(chunk, zlib.crc32(bytes([kind]))) & 0xFFFFFFFF == crc
        pos += 7 + length
        if kind == 1:
            out.append(chunk)
        elif kind == 2:
            pending = chunk
        else:
            pending += chunk
            if kind == 4:
                out.append(pending)
    records = []
    for raw in out:
        r = wandb_internal_pb2.Record()
        r.ParseFromString(raw)
        records.append(r)
    return records


def wandb_history(run_dir):
    """{step: {key: value}} of an offline run directory, and its run id."""
    (path,) = glob.glob(os.path.join(run_dir, "run-*.wandb"))
    history, run_id = {}, None
    for r in wandb_records(path):
        kind = r.WhichOneof("record_type")
        if kind == "run":
            run_id = r.run.run_id
        elif kind == "history":
            row = {i.key or "/".join(i.nested_key): json.loads(i.value_json)
                   for i in r.history.item}
            history[r.history.step.num] = row
    return history, run_id


def test_a_killed_and_resumed_run_reads_back_the_same_keys_and_steps(tmp_path):
    workdir = str(tmp_path / "run")
    args = ["--config=configs/cartpole_balance.py:td3", f"--workdir={workdir}", *SINKS_ON,
            *flag_overrides(num_steps=300)]
    # Killed at update 130 (step 230): after the checkpoint at step 200, with rows after it
    # in every file; the resume writes them again.
    killed = run_binary(args, env={"IRA_FAULT": "update:130"})
    assert killed.returncode == -9, killed.stderr[-2000:]
    first = tensorboard_scalars(os.path.join(workdir, "tensorboard"))[1]
    assert max(s for s, _ in first["train/episode_return"]) > 200  # rows after the checkpoint
    done = run_binary(args)
    assert done.returncode == 0, done.stderr[-2000:]
    expected = by_key(jsonl_rows(workdir))

    # TensorBoard: one logdir, a file per start; the reader drops the killed process's rows
    # after its checkpoint, so every key has exactly the JSONL's steps and values.
    acc, scalars = tensorboard_scalars(os.path.join(workdir, "tensorboard"))
    assert len(glob.glob(os.path.join(workdir, "tensorboard", "events.out.tfevents.*"))) == 2
    clock = {k: scalars.pop(k) for k in ("clock/frame", "clock/update")}
    assert set(scalars) == set(expected)
    for key, rows in expected.items():
        assert [s for s, _ in scalars[key]] == [s for s, _ in rows], key
        assert [v for _, v in scalars[key]] == pytest.approx([v for _, v in rows], rel=1e-6)
    frames = {r["step"]: r["frame"] for r in jsonl_rows(workdir)}
    assert dict(clock["clock/frame"]) == frames
    hparams = acc.PluginTagToContent("hparams")
    from tensorboard.plugins.hparams import plugin_data_pb2

    info = plugin_data_pb2.HParamsPluginData.FromString(
        hparams["_hparams_/session_start_info"]).session_start_info
    assert info.hparams["algorithm"].string_value == "td3"
    assert info.hparams["agent.batch_size"].number_value == 32

    # W&B: two offline sessions of one run id (the one in the workdir); the newest holds the
    # whole history (the killed one's service lost what it had not written).
    with open(os.path.join(workdir, "wandb-run-id")) as f:
        run_id = f.read().strip()
    dirs = sorted(glob.glob(os.path.join(workdir, "wandb", "offline-run-*")))
    assert [d.endswith("-" + run_id) for d in dirs] == [True, True]
    history, rid = wandb_history(dirs[1])
    assert rid == run_id
    for key, rows in expected.items():
        assert [s for s in sorted(history) if key in history[s]] == [s for s, _ in rows], key
        for s, v in rows:
            assert history[s][key] == pytest.approx(v, rel=1e-9), (key, s)
    assert {s: row["frame"] for s, row in history.items()} == frames


def test_switching_the_sinks_on_at_a_resume_brings_the_history_so_far_and_the_video(
        tmp_path):
    from .test_sinks import rendering_unavailable

    workdir = str(tmp_path / "run")
    args = ["--config=configs/cartpole_balance.py:td3", f"--workdir={workdir}",
            "--config.logging.rerun.enabled=False", "--config.logging.mcap.enabled=False"]
    first = run_binary([*args, *flag_overrides(num_steps=200)])
    assert first.returncode == 0, first.stderr[-2000:]
    no_render = rendering_unavailable()
    done = run_binary([*args, *SINKS_ON[:3], *flag_overrides(num_steps=300, **{
        "logging.render.enabled": no_render is None, "logging.render.every_evals": 1})])
    assert done.returncode == 0, done.stderr[-2000:]
    expected = by_key(jsonl_rows(workdir))
    scalars = tensorboard_scalars(os.path.join(workdir, "tensorboard"))[1]
    (run_dir,) = glob.glob(os.path.join(workdir, "wandb", "offline-run-*"))
    history, _ = wandb_history(run_dir)
    for key, rows in expected.items():
        assert [s for s, _ in scalars[key]] == [s for s, _ in rows], key
        assert [s for s in sorted(history) if key in history[s]] == [s for s, _ in rows], key
    assert min(s for s, _ in expected["eval/return"]) == 100  # from before the sinks were on
    if no_render:
        pytest.skip(f"the video part needs off-screen rendering: {no_render}")
    # The resumed run's evaluation at step 300, rendered: a GIF in TensorBoard, an MP4 in W&B.
    acc, _ = tensorboard_scalars(os.path.join(workdir, "tensorboard"))
    (image,) = acc.Images("eval/video")
    assert (image.step, image.width, image.height) == (300, 320, 240)
    assert image.encoded_image_string[:6] == b"GIF89a"
    row = history[300]
    assert row["eval/video/_type"] == "video-file"
    with open(os.path.join(run_dir, "files", row["eval/video/path"]), "rb") as f:
        assert f.read(12)[4:8] == b"ftyp"  # an MP4
    assert not os.listdir(os.path.join(workdir, "wandb", "media-tmp"))


def test_the_sinks_leave_the_learning_unchanged(tmp_path):
    """The same run in-process with and without both sinks: the same JSONL rows."""
    from ira import configlib
    from ira.loop import Trainer

    def rows(workdir, **logging):
        os.makedirs(workdir)
        cfg = configlib.resolve(tiny_config("ira", num_steps=200, **{
            "logging.rerun.enabled": False, "logging.mcap.enabled": False, **logging}))
        random.seed(3)  # the order of ira.main: the global RNGs seeded, then the sinks built
        np.random.seed(3)
        torch.manual_seed(3)
        logger, hooks = sinks.build(cfg, workdir, seed=3)
        trainer = Trainer(cfg, workdir, 3, "cpu", logger, hooks)
        trainer.run()
        trainer.close()
        logger.close()
        return [{k: v for k, v in r.items() if k != "wall" and not k.startswith(("perf/",
                                                                               "eval/seconds"))}
                for r in jsonl_rows(workdir)]

    on = {"logging.tensorboard.enabled": True, "logging.wandb.enabled": True,
          "logging.wandb.mode": "offline"}
    plain = rows(str(tmp_path / "plain"))
    assert rows(str(tmp_path / "sinks"), **on) == plain
    assert os.path.isdir(tmp_path / "sinks" / "tensorboard")


@pytest.mark.parametrize("package,flag", [("tensorboard", "tensorboard"), ("wandb", "wandb")])
def test_enabled_but_not_installed_is_one_line_before_anything_is_written(tmp_path, package,
                                                                          flag):
    workdir = tmp_path / "run"
    code = (f"import sys, runpy; sys.modules[{package!r}] = None; sys.argv = sys.argv[1:]; "
            "runpy.run_module('ira.main', run_name='__main__')")
    done = subprocess.run(
        [sys.executable, "-c", code, "ira.main", "--config=configs/cartpole_balance.py:td3",
         f"--workdir={workdir}", f"--config.logging.{flag}.enabled=True"],
        cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), done.stderr
    assert "pip install -r requirements-extras.txt" in lines[0] and package in lines[0]
    assert not workdir.exists()


def test_wandb_settings_are_checked():
    c = tiny_config("td3")
    c.logging.wandb.mode = "cloud"
    with pytest.raises(ConfigError, match="logging.wandb.mode must be one of online, offline"):
        settings.read(c)
    c.logging.wandb.mode, c.logging.wandb.project = "offline", " "
    with pytest.raises(ConfigError, match="set --config.logging.wandb.project"):
        settings.read(c)
