"""The Rerun and MCAP sinks, read back with their own readers; resume; the 3D scene."""

import copy
import glob
import json
import os
import shutil
import subprocess
import sys
from collections import Counter

import numpy as np
import pytest
import torch

from ira import configlib, sinks
from ira.configlib import ConfigError
from ira.logger import Clock, EpisodeRecord, Sink
from ira.sinks import mcap_sink, scene, settings
from ira.sinks.rerun_sink import segments

from .helpers import tiny_config

# A tiny IRA run: evaluations at steps 100 and 200 (rendered at the first only, as
# render.every_evals=2), checkpoints at 100 and 200, 25-step episodes on cartpole.
RUN = dict(num_steps=200, eval_every=100, checkpoint_every=100)
EPISODE = 25
_CACHE: dict = {}


class Capture(Sink):
    """Keeps copies of what the logger sent, to compare with what the files hold."""

    def __init__(self):
        self.episodes, self.probes, self.rows = [], [], []

    def episode(self, clock, record):
        self.episodes.append((clock, copy.deepcopy(record)))

    def probe(self, clock, data):
        self.probes.append((clock, copy.deepcopy(data)))

    def scalars(self, clock, values):
        self.rows.append((clock, dict(values)))


def rendering_unavailable() -> str | None:
    from ira.rendering import RenderingUnavailableError
    from ira.sinks.render import ensure_backend

    try:
        ensure_backend()
    except RenderingUnavailableError as e:
        return str(e)
    return None


def run_config(render: bool):
    """The tiny run's config, every recording sink on (whatever the shared tiny defaults)."""
    return configlib.resolve(tiny_config("ira", **RUN, **{
        "logging.render.enabled": render, "logging.rerun.enabled": True,
        "logging.mcap.enabled": True, "logging.scene.enabled": True,
        "logging.probes.num": 4, "logging.render.every_evals": 2}))


def run_tiny(workdir: str, render: bool):
    """Trains the tiny run in-process with a Capture sink; returns (capture, trainer)."""
    from ira.loop import Trainer

    cfg = run_config(render)
    logger, hooks = sinks.build(cfg, workdir, seed=0)
    capture = Capture()
    logger.sinks.append(capture)
    trainer = Trainer(cfg, workdir, 0, "cpu", logger, hooks)
    trainer.run()
    trainer.close()
    logger.close()
    return capture, trainer


def tiny_run(tmp_path_factory):
    """The tiny run's workdir and capture, made once per test session (shared with
    test_replay_mcap.py)."""
    if "run" not in _CACHE:
        reason = rendering_unavailable()
        workdir = str(tmp_path_factory.mktemp("sinks") / "ira")
        os.makedirs(workdir)
        capture, _ = run_tiny(workdir, render=reason is None)
        _CACHE["run"] = (workdir, capture, reason)
    return _CACHE["run"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return tiny_run(tmp_path_factory)


# ---------------------------------------------------------------------- Rerun


def read_rrd(paths):
    """entity path -> rows, and the recording ids, over segment files."""
    from rerun.chunk import RrdReader

    rows, ids, timelines = Counter(), set(), {}
    for path in paths:
        reader = RrdReader(path)
        assert reader.blueprints(), f"{path} has no default blueprint"
        ids.update(r.recording_id for r in reader.recordings())
        for chunk in reader.stream().to_chunks():
            rows[chunk.entity_path] += chunk.num_rows
            timelines.setdefault(chunk.entity_path, set()).update(chunk.timeline_names)
    return rows, ids, timelines


def scalar_values(paths, entity):
    """[(step, value)] of a scalar entity over segment files."""
    from rerun.chunk import RrdReader

    out = []
    for path in paths:
        for chunk in RrdReader(path).stream().to_chunks():
            if chunk.entity_path == entity and not chunk.is_static:
                d = chunk.to_record_batch().to_pydict()
                out += [(s, v[0]) for s, v in zip(d["step"], d["Scalars:scalars"])]
    return sorted(out)


def test_rerun_segments_read_back(run):
    workdir, capture, no_render = run
    segs = [p for _, p in segments(workdir)]
    # Segment 0 up to the first checkpoint, 1 up to the second: nothing after it.
    assert [os.path.basename(p) for p in segs] == ["recording-0000.rrd", "recording-0001.rrd"]
    verify = subprocess.run([os.path.join(os.path.dirname(sys.executable), "rerun"), "rrd",
                             "verify", *segs], capture_output=True, text=True,
                            env={**os.environ, "CI": "true"})
    assert verify.returncode == 0, verify.stderr
    rows, ids, timelines = read_rrd(segs)
    assert len(ids) == 1  # one recording across segments
    train_rows = sum(1 for _, v in capture.rows if "train/critic_loss" in v)
    for key in ("train/critic_loss", "train/td_loss", "train/rde_loss", "train/actor_loss",
                "train/gag_loss", "train/actor_q_loss", "train/mu", "train/q1", "train/q2",
                "train/target_q", "ira/distance_mean"):
        assert rows[f"/{key}"] == train_rows, key
    for key in ("eval/return", "eval/overestimation", "eval/q_mean", "eval/mc_return_mean"):
        assert rows[f"/{key}"] == 2, key
    assert timelines["/train/critic_loss"] >= {"step", "frame", "update"}
    assert rows["/train/episode_return"] == 200 // EPISODE
    ep = "/eval/episode_0"
    for name in ("reward", "discount", "mc_return", "q/q1", "q/q2", "q/min", "action", "obs",
                 "neighbours/distance", "neighbours/target_q", "neighbours/opt"):
        assert rows[f"{ep}/{name}"] == 2 * EPISODE, name
    assert rows[f"{ep}/camera"] == (0 if no_render else (EPISODE + 1) // 2)
    # The 3D scene: static geoms once per segment, a pose per moving body and step.
    assert rows["/world/cart"] == 2 * EPISODE and rows["/world/pole_1"] == 2 * EPISODE
    assert rows["/world/world/floor"] >= 2 and rows["/world/cart/cart"] >= 2
    # Probes at both evaluations (IRA retrieves once the buffer holds k actions).
    assert rows["/probes/p0/neighbours/distance"] == 2 and rows["/probes/p3/action/pi"] == 2
    # Values equal what the loop logged.
    logged = [(c.step, v["eval/overestimation"]) for c, v in capture.rows
              if "eval/overestimation" in v]
    assert scalar_values(segs, "/eval/overestimation") == logged


def test_probes_are_fixed_states_with_ranked_neighbours(run):
    _, capture, _ = run
    (_, first), (_, second) = capture.probes
    np.testing.assert_array_equal(first["obs"], second["obs"])  # chosen once per run
    assert first["obs"].shape == (4, 5) and first["pi"].shape == (4, 1)
    k = 4
    assert first["distances"].shape == (4, k) and first["target_q"].shape == (4, k)
    assert np.all(np.diff(first["distances"], axis=1) >= 0)  # nearest first
    rows = np.arange(4)
    assert np.all(first["target_q"][rows, first["opt"]] >= first["target_q"][rows, first["sub"]])
    np.testing.assert_array_equal(first["a_opt"], first["neighbours"][rows, first["opt"]])


# ---------------------------------------------------------------------- MCAP


def test_mcap_episode_files_read_back(run):
    workdir, capture, no_render = run
    files = mcap_sink.episode_files(os.path.join(workdir, "mcap"))
    assert [os.path.basename(f) for f in files] == ["eval-000000100-00.mcap",
                                                    "eval-000000200-00.mcap"]
    for path, (clock, rec) in zip(files, capture.episodes):
        ep = mcap_sink.read_file(path)
        assert ep.truncated is None and ep.chunks >= 1
        counts = {t: len(m) for t, m in ep.messages.items()}
        for topic in mcap_sink.STEP_TOPICS:
            assert counts[topic] == rec.length == EPISODE, topic
        assert ep.schemas["/obs"] == "ira.Observation"
        rendered = clock.step == 100 and not no_render
        assert counts.get("/camera", 0) == (13 if rendered else 0)
        if rendered:
            assert ep.schemas["/camera"] == "foxglove.CompressedImage"
            _, _, img = ep.messages["/camera"][1]
            assert set(img) == {"timestamp", "frame_id", "data", "format"}
            assert img["format"] == "jpeg" and img["timestamp"] == {"sec": 0, "nsec": 40_000_000}
        # Decoded values equal the logged float32 arrays; times are simulator time.
        msgs = {t: [m for _, _, m in ep.messages[t]] for t in ep.messages}
        np.testing.assert_array_equal(np.float32([m["obs"] for m in msgs["/obs"]]), rec.obs)
        np.testing.assert_array_equal(np.float32([m["action"] for m in msgs["/action"]]),
                                      rec.action)
        np.testing.assert_array_equal(np.float32([m["reward"] for m in msgs["/reward"]]),
                                      rec.reward)
        np.testing.assert_array_equal(np.float32([m["q"] for m in msgs["/q"]]), rec.q)
        np.testing.assert_array_equal(np.float32([m["q2"] for m in msgs["/q"]]), rec.q[:, 1])
        np.testing.assert_array_equal(np.float32([m["actions"] for m in msgs["/neighbours"]]),
                                      rec.neighbours)
        np.testing.assert_array_equal(np.float32([m["target_q"] for m in msgs["/neighbours"]]),
                                      rec.neighbour_q)
        assert [t for t, _, _ in ep.messages["/obs"]] == [t * 20_000_000 for t in range(25)]
        assert ep.episode["step"] == str(clock.step) and ep.episode["length"] == "25"
        assert json.loads(ep.run["config"])["algorithm"] == "ira"
        assert ep.run["seed"] == "0" and ep.run["commit"] and \
            "mcap" in json.loads(ep.run["packages"])

        def keys(x):
            if isinstance(x, dict):
                for k, v in x.items():
                    yield k
                    yield from keys(v)

        assert not any("." in k for m in msgs.values() for msg in m for k in keys(msg))
        assert not any("." in t for t in ep.messages)


# ---------------------------------------------------------------------- resume


def test_resume_from_checkpoint_continues_without_duplicates(run, tmp_path):
    """Resume the tiny run from its first checkpoint, as after a crash past it."""
    from ira.loop import Trainer

    source, _, no_render = run
    workdir = str(tmp_path / "resumed")
    shutil.copytree(source, workdir)
    state = torch.load(os.path.join(workdir, "checkpoint.prev.pt"), weights_only=True)
    assert state["run"]["step"] == 100
    before = read_rrd([p for _, p in segments(workdir)])[1]
    cfg = run_config(render=no_render is None)
    logger, hooks = sinks.build(cfg, workdir, seed=0, start_step=100)
    trainer = Trainer(cfg, workdir, 0, "cpu", logger, hooks)
    trainer.load_checkpoint(state)
    assert hooks.probe_obs is not None  # the probes survive the resume
    trainer.run()
    trainer.close()
    logger.close()
    segs = [p for _, p in segments(workdir)]
    assert len(segs) == 2  # the segment after the checkpoint was replaced, not duplicated
    rows, ids, _ = read_rrd(segs)
    assert ids == before
    assert rows["/eval/return"] == 2 and rows["/eval/episode_0/reward"] == 2 * EPISODE
    assert [s for s, _ in scalar_values(segs, "/eval/return")] == [100, 200]
    files = mcap_sink.episode_files(os.path.join(workdir, "mcap"))
    assert [os.path.basename(f) for f in files] == ["eval-000000100-00.mcap",
                                                    "eval-000000200-00.mcap"]


def test_truncate_drops_only_what_follows_the_position(tmp_path):
    """Sink contract with synthetic data: position() marks, truncate() cuts back to it."""
    from ira.sinks.mcap_sink import McapSink
    from ira.sinks.rerun_sink import RerunSink

    context = type("Ctx", (), {"control_timestep": 0.01, "scene": None})()
    rec = fake_record(10)
    r = RerunSink(str(tmp_path), "t", 80, 0, scene_source=context)
    m = McapSink(str(tmp_path), 4096, "zstd", 80, context, {"seed": "0"})
    for sink in (r, m):
        sink.scalars(Clock(10, 20, 5), {"train/x": 1.0})
        sink.episode(Clock(10, 20, 5), rec)
    pos = {"r": r.position(), "m": m.position()}
    for sink in (r, m):
        sink.episode(Clock(20, 40, 15), rec)
        sink.flush()  # a crash now: segment 1 and eval-20 exist but follow the checkpoint
    r2 = RerunSink(str(tmp_path), "t", 80, 0, scene_source=context)
    m2 = McapSink(str(tmp_path), 4096, "zstd", 80, context, {"seed": "0"})
    r2.truncate(pos["r"])
    m2.truncate(pos["m"])
    assert [i for i, _ in segments(str(tmp_path))] == [0]
    assert [os.path.basename(f) for f in mcap_sink.episode_files(str(tmp_path / "mcap"))] \
        == ["eval-000000010-00.mcap"]
    for sink in (r2, m2):
        sink.episode(Clock(20, 40, 15), rec)
        sink.close()
    rows, ids, _ = read_rrd([p for _, p in segments(str(tmp_path))])
    assert ids == {r.recording_id} and rows["/eval/episode_0/reward"] == 20
    assert rows["/train/x"] == 1


def fake_record(T: int, obs_dim: int = 3, act_dim: int = 2) -> EpisodeRecord:
    rng = np.random.default_rng(0)
    return EpisodeRecord(
        index=0, obs=rng.normal(size=(T, obs_dim)).astype(np.float32),
        action=rng.uniform(-1, 1, (T, act_dim)).astype(np.float32),
        reward=rng.uniform(size=T).astype(np.float32), discount=np.ones(T, np.float32),
        q=rng.normal(size=(T, 2)).astype(np.float32), mc_return=np.zeros(T, np.float32),
        frames_per_step=2)


# ---------------------------------------------------------------------- scene

_MJCF = """
<mujoco>
  <asset><mesh name="tet" vertex="0 0 0  1 0 0  0 1 0  0 0 1"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.1"/>
    <body name="torso" pos="0 0 1" quat="0.7071068 0 0.7071068 0">
      <freejoint/>
      <geom name="box" type="box" size="0.1 0.2 0.3" rgba="1 0 0 1"/>
      <geom name="ball" type="sphere" size="0.05" pos="0.3 0 0"/>
      <geom name="limb" type="capsule" size="0.02 0.15" pos="0 0.3 0"/>
      <geom name="can" type="cylinder" size="0.03 0.1"/>
      <geom name="egg" type="ellipsoid" size="0.1 0.05 0.02"/>
      <geom name="tet" type="mesh" mesh="tet"/>
      <geom name="hidden" type="box" size="1 1 1" group="3"/>
      <body name="empty" pos="1 0 0"><joint type="hinge"/><geom type="sphere" size="0.1"
        rgba="0 0 0 0"/></body>
    </body>
  </worldbody>
</mujoco>
"""


def test_scene_from_model_and_quaternion_order(tmp_path):
    import mujoco
    import rerun as rr

    model = mujoco.MjModel.from_xml_string(_MJCF)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    s = scene.Scene.from_model(model)
    kinds = {g.name: g.kind for g in s.geoms}
    assert kinds == {"floor": scene.PLANE, "box": scene.BOX, "ball": scene.SPHERE,
                     "limb": scene.CAPSULE, "can": scene.CYLINDER, "egg": scene.ELLIPSOID,
                     "tet": scene.MESH}  # the group-3 and transparent geoms are not drawn
    tet = next(g for g in s.geoms if g.kind == scene.MESH)
    assert tet.vertices.shape == (4, 3) and tet.faces.shape == (4, 3)
    assert s.moving.tolist() == [1]  # torso; the world body never moves
    # MuJoCo wxyz -> Rerun xyzw.
    np.testing.assert_allclose(scene.xyzw(data.xquat[1]), [0, 0.7071068, 0, 0.7071068],
                               atol=1e-6)
    rec = rr.RecordingStream("scene_test", recording_id="s")
    path = str(tmp_path / "scene.rrd")
    rec.save(path)
    s.log_static(rec)
    T = 3
    s.log_poses(rec, [rr.TimeColumn("frame", sequence=np.arange(T))],
                np.repeat(data.xpos[None], T, 0), np.repeat(data.xquat[None], T, 0))
    rec.flush()
    rec.disconnect()
    rows, _, _ = read_rrd_no_blueprint(path)
    assert rows["/world/torso"] == T and rows["/world/torso/tet"] == 2  # transform + mesh
    assert rows["/world/world/floor"] == 2 and "/world/torso/hidden" not in rows


def read_rrd_no_blueprint(path):
    from rerun.chunk import RrdReader

    rows = Counter()
    for chunk in RrdReader(path).stream().to_chunks():
        rows[chunk.entity_path] += chunk.num_rows
    return rows, None, None


# ---------------------------------------------------------------------- config


@pytest.mark.parametrize("path,value,match", [
    ("logging.render.height", 1000, "off-screen buffer"),
    ("logging.render.stride", 0, "logging.render.stride must be an integer >= 1"),
    ("logging.render.camera", -2, "logging.render.camera"),
    ("logging.render.jpeg_quality", 101, "jpeg_quality"),
    ("logging.mcap.compression", "gzip", "zstd, lz4, none"),
    ("logging.probes.num", -1, "logging.probes.num"),
])
def test_bad_logging_values_get_one_line_errors(path, value, match):
    cfg = tiny_config("ira", **{path: value})
    with pytest.raises(ConfigError, match=match) as e:
        settings.read(cfg)
    assert "\n" not in str(e.value)


def test_camera_out_of_range_is_a_config_error():
    from ira.envs import DMCEnv
    from ira.sinks.render import FrameSchedule

    s = settings.read(tiny_config("ira", **{"logging.render.camera": 7}))
    env = DMCEnv("cartpole", "balance", 0, 2)
    try:
        with pytest.raises(ConfigError, match="cartpole has 2 camera"):
            FrameSchedule(s.render).render_fn()(env, 0)
    finally:
        env.close()


def test_sinks_off_write_nothing_and_skip_the_work(tmp_path):
    from types import SimpleNamespace

    cfg = configlib.resolve(tiny_config("ira", **{"logging.rerun.enabled": False,
                                                  "logging.mcap.enabled": False}))
    logger, hooks = sinks.build(cfg, str(tmp_path), seed=0)
    trainer = SimpleNamespace(state=SimpleNamespace(evals=[]))
    assert hooks.render_fn(trainer) is None and hooks.bodies_fn(trainer) is None
    assert not hooks.wants_probes
    assert [type(s).__name__ for s in logger.sinks] == ["ConsoleSink", "JsonlSink"]
    logger.close()
    assert not glob.glob(str(tmp_path / "recording-*")) and not (tmp_path / "mcap").exists()


def test_render_cadence():
    from ira.sinks.render import FrameSchedule

    s = settings.read(tiny_config("ira", **{"logging.render.stride": 3,
                                            "logging.render.max_frames": 4,
                                            "logging.render.every_evals": 2}))
    sched = FrameSchedule(s.render)
    assert [t for t in range(30) if sched.step_due(t)] == [0, 3, 6, 9]
    assert [e for e in range(5) if sched.evaluation_due(e)] == [0, 2, 4]


def test_rendering_and_poses_leave_the_episode_unchanged():
    """Recording must not change what it records: the same episode with and without."""
    from ira.envs import DMCEnv
    from ira.sinks.render import FrameSchedule

    s = settings.read(tiny_config("ira"))
    if rendering_unavailable():
        pytest.skip(f"rendering is unavailable here: {rendering_unavailable()}")
    actions = np.random.default_rng(0).uniform(-1, 1, (12, 1)).astype(np.float32)
    runs = []
    for record in (True, False):
        env = DMCEnv("cartpole", "balance", 3, 2)
        render = FrameSchedule(s.render).render_fn()
        obs = [env.reset()]
        for t, a in enumerate(actions):
            if record:
                assert render(env, t) is not None or t % 2
                env.physics.data.xpos.copy()
            obs.append(env.step(a).obs)
        env.close()
        runs.append(np.array(obs))
    np.testing.assert_array_equal(runs[0], runs[1])
