"""Where Rerun's 3D view looks, computed without a viewer (what the tests check).

Rerun 0.41's 3D view places its eye in one of two ways (re_view_spatial, `eye.rs` and
`ui_3d.rs`):

- automatic (no tracked entity, no interaction): it orbits the centre of the scene's
  current bounding box (every shape in the view at the time cursor) from 1.5 times the
  box's half diagonal, looking along (0.25, 0.75, -0.25) (x right, y forward, z up);
- tracking an entity (the blueprint's `tracking_entity`, here `world/focus`): it looks at
  that entity's bounding-box centre along the blueprint's eye direction; when the view
  first meets the entity, from 1.5 times the entity's bounding radius, or, for an entity
  as small as our focus point, 1.5 times the scene's; a view that appears before the
  entity has any data keeps the blueprint's own eye distance.

Either way a scene whose bounding box is the whole floor (dm_control's walker: 500 m)
leaves the body a few pixels wide, which is what users saw (issue 43). So the Rerun scene
leaves out static shapes larger than `STATIC_MAX_EXTENT` (the floors; the view's grid
stands in for them), world/focus carries two invisible points spanning a cube of the
body's reach (`reach`), and the blueprint's eye stands `eye_distance` of it away. `check`
measures, for a recorded episode, the body in each of these eyes: whether every shape of
it projects inside the view and how much of the view it spans.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ira.sinks import scene as scene_lib

STATIC_MAX_EXTENT = 5.0  # m: static shapes larger than this are not drawn in Rerun
FOV_Y = math.radians(55.0)  # Rerun's default vertical field of view
MIN_HALF = 0.1  # m: the smallest half-size of the tracked box
ASPECT = 1.0  # width / height of the Evaluation tab's 3D panel (about 960 x 950 px)
AUTO_DIR = np.array([0.25, 0.75, -0.25]) / np.linalg.norm([0.25, 0.75, -0.25])


def drawn(primitives: list[scene_lib.Primitive]) -> list[scene_lib.Primitive]:
    """The primitives the Rerun scene draws: all but static (world-body) shapes larger than
    STATIC_MAX_EXTENT, i.e. the floors."""
    return [p for p in primitives if not too_large(p)]


def too_large(p: scene_lib.Primitive) -> bool:
    if p.body != scene_lib.WORLD_FRAME:
        return False
    if p.kind == scene_lib.MESH_P:
        v = np.asarray(p.vertices, np.float64)
        return bool(len(v)) and float((v.max(0) - v.min(0)).max()) > STATIC_MAX_EXTENT
    return float(np.max(p.size)) > STATIC_MAX_EXTENT


def _rotation(quat_wxyz: np.ndarray) -> np.ndarray:
    """[..., 4] (w, x, y, z) -> [..., 3, 3]."""
    q = np.asarray(quat_wxyz, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _local_corners(p: scene_lib.Primitive) -> np.ndarray:
    """[N, 3] points bounding the primitive in its body's frame."""
    if p.kind == scene_lib.MESH_P:
        return np.asarray(p.vertices, np.float64)
    h = np.asarray(p.size, np.float64) / 2
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    return np.asarray(p.pos, np.float64) + (_rotation(p.quat) @ (signs * h).T).T


@dataclasses.dataclass(frozen=True)
class Points:
    """World-frame corner points of the drawn shapes over an episode: body [T, N, 3] (the
    moving bodies' shapes), static [M, 3] (the world body's)."""

    body: np.ndarray
    static: np.ndarray


def world_points(primitives: list[scene_lib.Primitive], body_names: list[str],
                 body_pos: np.ndarray, body_quat: np.ndarray) -> Points:
    """The drawn primitives' corners at every step: body_pos [T, nbody, 3], body_quat
    [T, nbody, 4] (wxyz), column b belonging to body_names[b]."""
    index = {n: b for b, n in enumerate(body_names)}
    static, moving = [], []
    for p in drawn(primitives):
        local = _local_corners(p)
        if p.body == scene_lib.WORLD_FRAME:
            static.append(local)
            continue
        b = index[p.body]
        rot = _rotation(body_quat[:, b])                           # [T, 3, 3]
        moving.append(body_pos[:, b, None, :] + np.einsum("tij,nj->tni", rot, local))
    T = body_pos.shape[0]
    return Points(np.concatenate(moving, 1) if moving else np.zeros((T, 0, 3)),
                  np.concatenate(static, 0) if static else np.zeros((0, 3)))


@dataclasses.dataclass(frozen=True)
class Eye:
    position: np.ndarray  # [3]
    target: np.ndarray  # [3]


def auto_eye(lo: np.ndarray, hi: np.ndarray) -> Eye:
    """Rerun 0.41's automatic eye for a scene bounding box [lo, hi] (`default_eye`)."""
    center, radius = (lo + hi) / 2, 1.5 * float(np.linalg.norm((hi - lo) / 2))
    radius = radius if radius > 0 else 1.0
    return Eye(center - radius * AUTO_DIR, center)


def tracked_eye(focus: np.ndarray, direction: np.ndarray, distance: float) -> Eye:
    """An eye on `focus` from `distance` along `direction` (from the eye to the target)."""
    d = np.asarray(direction, np.float64) / np.linalg.norm(direction)
    return Eye(np.asarray(focus, np.float64) - distance * d, np.asarray(focus, np.float64))


def project(eye: Eye, points: np.ndarray) -> np.ndarray:
    """points [N, 3] -> [N, 3]: screen x, y in [-1, 1] inside the view (z up is the view's
    up), and the depth along the view direction."""
    fwd = eye.target - eye.position
    fwd = fwd / np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right = right / np.linalg.norm(right)
    up = np.cross(right, fwd)
    rel = np.asarray(points, np.float64) - eye.position
    depth = rel @ fwd
    t = math.tan(FOV_Y / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = (rel @ right) / (depth * t * ASPECT)
        y = (rel @ up) / (depth * t)
    return np.stack([x, y, depth], -1)


@dataclasses.dataclass(frozen=True)
class Framing:
    """The body in one eye over an episode: inside (every step's shapes project into the
    view, in front of the eye), and the smallest share of the view's height (or width,
    the larger of the two) the body spans at any step."""

    inside: bool
    min_share: float


def measure(eyes: list[Eye], body: np.ndarray) -> Framing:
    """eyes: one per step; body [T, N, 3]."""
    inside, shares = True, []
    for eye, pts in zip(eyes, body):
        s = project(eye, pts)
        inside &= bool(np.all(s[:, 2] > 0) and np.all(np.abs(s[:, :2]) <= 1.0))
        span = s[:, :2].max(0) - s[:, :2].min(0)
        shares.append(float(span.max()) / 2)
    return Framing(inside, min(shares) if shares else 0.0)


def reach(points: Points, focus: np.ndarray, minimum: float = MIN_HALF) -> float:
    """The body's reach from the tracked point over an episode: the largest |x - focus|
    (max norm) over the drawn body shapes' corners, at least `minimum` (m)."""
    if points.body.shape[1] == 0:
        return minimum
    return max(float(np.abs(points.body - focus[:, None, :]).max()), minimum)


def eye_distance(half: float) -> float:
    """How far Rerun's tracking eye stands from a tracked entity whose bounding box is a cube
    of half-size `half`: 1.5 times its bounding-sphere radius."""
    return 1.5 * math.sqrt(3.0) * half


def check(points: Points, focus: np.ndarray, direction: np.ndarray, half: float,
          blueprint_distance: float) -> dict[str, Framing]:
    """The body over an episode in each of Rerun's eyes (module docstring). focus [T, 3]:
    the tracked position per step, whose entity spans a cube of half-size `half` around it;
    direction: the blueprint's eye direction; blueprint_distance: its eye distance."""
    T = points.body.shape[0]
    auto = []
    for t in range(T):
        allp = np.concatenate([points.body[t], points.static, [focus[t] - half],
                               [focus[t] + half]], 0)
        auto.append(auto_eye(allp.min(0), allp.max(0)))
    first = [tracked_eye(focus[t], direction, eye_distance(half)) for t in range(T)]
    late = [tracked_eye(focus[t], direction, blueprint_distance) for t in range(T)]
    return {"automatic": measure(auto, points.body),
            "tracking, view opened after the data": measure(first, points.body),
            "tracking, view opened before the data": measure(late, points.body)}
