"""Every task config's 3D scene (and some tasks reached by --config.env.domain/task) as the
Rerun sink writes it, read back: no floor-sized bounding box, every shape with a size, the
body inside each of Rerun's eyes (`ira/sinks/framing.py`); and the series that are
undefined for a run are not logged."""

import glob
import importlib
import os
from types import SimpleNamespace

import numpy as np
import pytest

from ira import envs
from ira.logger import Clock, EpisodeRecord
from ira.sinks import framing, rerun_sink
from ira.sinks.scene import Scene

from .helpers import ROOT

CONFIGS = sorted(os.path.relpath(p, ROOT) for p in
                 glob.glob(os.path.join(ROOT, "configs", "*.py")) +
                 glob.glob(os.path.join(ROOT, "configs", "gym", "*.py"))
                 if os.path.basename(p) not in ("__init__.py", "base.py", "common.py"))
STEPS = 60  # policy steps of the random episode each config is framed over
MIN_SHARE = 0.05  # the body spans at least this share of the view (walker's floor: 0.003)
SHAPES = {"Boxes3D:half_sizes", "Ellipsoids3D:half_sizes", "Cylinders3D:lengths",
          "Cylinders3D:radii", "Mesh3D:vertex_positions"}


def config_of(path: str):
    return importlib.import_module(path[:-3].replace(os.sep, ".")).get_config()


def random_episode(env, steps: int) -> EpisodeRecord:
    """A uniformly random episode with the world poses the evaluation hooks record."""
    rng = np.random.default_rng(0)
    env.reset()
    pos, quat, actions = [], [], []
    for _ in range(steps):
        data = env.physics.data
        pos.append(data.xpos.copy())
        quat.append(data.xquat.copy())
        actions.append(rng.uniform(-1, 1, env.act_dim).astype(np.float32))
        if env.step(actions[-1]).last:
            break
    T = len(actions)
    return EpisodeRecord(index=0, obs=np.zeros((T, env.obs_dim), np.float32),
                         action=np.array(actions), reward=np.zeros(T, np.float32),
                         discount=np.ones(T, np.float32), q=np.zeros((T, 2), np.float32),
                         mc_return=np.zeros(T, np.float32), frames_per_step=env.action_repeat,
                         body_pos=np.array(pos, np.float32), body_quat=np.array(quat, np.float32))


def read_poses(path: str, body_names: list[str], frames: np.ndarray):
    """The per-step poses the sink logged, as the evaluation hooks record them: body_pos
    [T, nbody, 3], body_quat [T, nbody, 4] (wxyz; the world and bodies without a logged
    pose at the origin), the logged world/focus translations [T, 3], and the bodies with a
    pose at every one of `frames` (the frame timeline's values of the episode's steps)."""
    from rerun.chunk import RrdReader

    rows: dict[str, dict[int, tuple]] = {}
    for chunk in RrdReader(path).stream().to_chunks():
        d = chunk.to_record_batch().to_pydict()
        if chunk.is_static or "Transform3D:translation" not in d:
            continue
        quats = d.get("Transform3D:quaternion", [None] * len(d["frame"]))
        for f, t, q in zip(d["frame"], d["Transform3D:translation"], quats):
            rows.setdefault(chunk.entity_path, {})[int(f)] = (t[0], q[0] if q else None)
    T, index = len(frames), {f"/world/{n}": b for b, n in enumerate(body_names)}
    pos = np.zeros((T, len(body_names), 3))
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (T, len(body_names), 1))
    posed = set()
    for entity, by_frame in rows.items():
        if entity not in index or not all(int(f) in by_frame for f in frames):
            continue
        b = index[entity]
        posed.add(body_names[b])
        for t, f in enumerate(frames):
            xyz, xyzw = by_frame[int(f)]
            pos[t, b] = xyz
            quat[t, b] = np.roll(xyzw, 1)  # xyzw -> wxyz
    focus = np.array([rows["/world/focus"][int(f)][0] for f in frames], np.float64)
    return pos, quat, focus, posed


def read_static(path: str) -> dict[str, dict]:
    from rerun.chunk import RrdReader

    out = {}
    for chunk in RrdReader(path).stream().to_chunks():
        if chunk.is_static and chunk.entity_path.startswith("/world"):
            out.setdefault(chunk.entity_path, {}).update(chunk.to_record_batch().to_pydict())
    return out


# dm_control tasks that no config names, reached as users do with --config.env.domain/task
# on another task's config: bodies on a table (manipulator), under water (fish, swimmer),
# fixed to the world (finger, acrobot) and a point on a plane.
OVERRIDES = [("finger", "spin"), ("fish", "swim"), ("swimmer", "swimmer6"),
             ("manipulator", "bring_ball"), ("acrobot", "swingup")]
CHEETAH = os.path.join("configs", "cheetah.py")
CASES = ([pytest.param(path, None, id=path) for path in CONFIGS]
         + [pytest.param(CHEETAH, task, id=f"{CHEETAH}:{task[0]}-{task[1]}")
            for task in OVERRIDES]
         # a known limit: point_mass's 1 cm ball is framed with its arena, so the automatic
         # eye shows it at 3 % of the view (MIN_SHARE 5 %); strict, so a fix is noticed
         + [pytest.param(CHEETAH, ("point_mass", "easy"), id=f"{CHEETAH}:point_mass-easy",
                         marks=pytest.mark.xfail(strict=True, reason="point_mass: a speck"))])


@pytest.mark.parametrize("config_path, override", CASES)
def test_every_task_frames_its_body(config_path, override, tmp_path):
    """The sink's scene of a random episode of each task: the shapes it logs are the
    drawn primitives (no floor), each with a size in every dimension; world/focus spans the
    body's reach; every moving body has a logged pose at every step (the recorded one); and
    in each of Rerun's eyes, with the blueprint's eye distance, every shape of the body at
    the logged poses lies inside the view at every step and spans a visible share of it."""
    from tests.test_sinks import blueprint_rows, read_focus_half

    config = config_of(config_path)
    if override is not None:
        config.env.domain, config.env.task = override
        config_path = f"{config_path} with env {override[0]}-{override[1]}"
    env = envs.make(config.env, 0)
    try:
        scene = Scene.from_model(env.physics.model)
        record = random_episode(env, STEPS)
    finally:
        env.close()
    sink = rerun_sink.RerunSink(str(tmp_path), "t", 80, rerun_sink.Layout(),
                                scene_source=SimpleNamespace(scene=scene, episode_frames=None))
    sink.episode(Clock(0, 0, 0), record)
    sink.close()
    (_, path), = rerun_sink.segments(str(tmp_path))
    static = read_static(path)
    drawn = framing.drawn(scene.primitives())
    shapes = {e for e, d in static.items() if SHAPES & set(d)}
    want = {f"/world/{p.body}/{p.name}" if p.body != "world" else f"/world/{p.name}"
            for p in drawn}
    assert shapes == want
    for entity in shapes:
        for key in SHAPES & set(static[entity]):
            values = np.array(static[entity][key][-1], np.float64)
            assert values.size and np.all(np.isfinite(values)), (entity, key)
            if key == "Mesh3D:vertex_positions":  # spans an area at least
                assert np.sum(np.ptp(values, axis=0) > 0) >= 2, (entity, key)
            else:  # half-sizes, lengths, radii: none zero (a flat box or disc is unseen)
                assert np.all(values > 0), (entity, key, values)
    half = read_focus_half(path)
    assert half == pytest.approx(sink.view.half) and half >= framing.MIN_HALF
    eye = {}
    for entity, c in blueprint_rows(path):
        if entity.endswith("/EyeControls3D"):
            eye = c
    distance = float(np.linalg.norm(np.subtract(eye["EyeControls3D:position"][0],
                                                eye["EyeControls3D:look_target"][0])))
    frames = np.arange(record.length) * record.frames_per_step
    body_pos, body_quat, focus, posed = read_poses(path, scene.body_names, frames)
    assert posed == {scene.body_names[int(b)] for b in scene.moving}
    assert {p.body for p in drawn} - {"world"} <= posed  # every drawn body shape moves
    moving = list(scene.moving)
    np.testing.assert_allclose(body_pos[:, moving], record.body_pos[:, moving], atol=1e-6)
    np.testing.assert_allclose(body_quat[:, moving], record.body_quat[:, moving], atol=1e-6)
    np.testing.assert_allclose(focus, record.body_pos[:, scene.focus], atol=1e-6)
    points = framing.world_points(drawn, scene.body_names, body_pos, body_quat)
    direction = -rerun_sink.EYE_OFFSET
    for name, framed in framing.check(points, focus, direction, half, distance).items():
        assert framed.inside, f"{config_path}: the body leaves the view ({name})"
        assert framed.min_share >= MIN_SHARE, f"{config_path}: the body is a speck ({name})"


def test_a_floor_sized_scene_fails_the_framing_check():
    """The check can fail: walker's 500 m floor in the scene (as before issue 43) leaves
    the body a speck in the tracking eye, whose distance then came from the floor."""
    env = envs.make(config_of(os.path.join("configs", "walker.py")).env, 0)
    try:
        scene = Scene.from_model(env.physics.model)
        record = random_episode(env, 20)
    finally:
        env.close()
    prims = scene.primitives()
    assert len(framing.drawn(prims)) < len(prims)  # the floor is left out
    saved = framing.STATIC_MAX_EXTENT
    try:
        framing.STATIC_MAX_EXTENT = np.inf
        points = framing.world_points(prims, scene.body_names, record.body_pos,
                                      record.body_quat)
    finally:
        framing.STATIC_MAX_EXTENT = saved
    focus = record.body_pos[:, scene.focus].astype(np.float64)
    allp = np.concatenate([points.body.reshape(-1, 3), points.static])
    old_half = float(np.linalg.norm((allp.max(0) - allp.min(0)) / 2)) / np.sqrt(3)
    framed = framing.check(points, focus, -rerun_sink.EYE_OFFSET, old_half,
                           framing.eye_distance(old_half))
    assert framed["tracking, view opened after the data"].min_share < MIN_SHARE
