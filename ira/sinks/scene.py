"""The 3D scene of an evaluation episode, from the physics itself (no pixels).

`Scene.from_model(model)` reads the visible geoms of a MuJoCo model once: type, size, pose
in its body's frame, colour, and mesh data. `Scene.primitives()` turns them into the shapes
both viewers draw (boxes, spheres/ellipsoids, cylinders, triangle meshes; a capsule is a
cylinder and two spheres, a plane a thin box drawn to scale), each in its body's frame. The
same primitives become

- in Rerun (`log_primitives`): static shapes under `world/<body>/<primitive>`, then one
  transform per moving body and step under `world/<body>` (`log_poses`), plus
  `world/focus`, the tracked body's position alone, which the 3D view's eye follows
  (translation only, so the camera does not spin when the body flips);
- in MCAP (`scene_update`, `frame_transforms`): one `foxglove.SceneUpdate` per episode with one
  frame-locked entity per body, and a `foxglove.FrameTransforms` per step
  (world -> body). `primitives_from_scene_update` reads them back for `tools/replay_mcap.py`.

Conventions: MuJoCo quaternions are (w, x, y, z), Rerun's and Foxglove's are (x, y, z, w):
`xyzw()` converts. Body poses are world-frame (`data.xpos`, `data.xquat`), so the body
entities sit side by side under `world/`, not nested along the kinematic tree.
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np

# mjtGeom values
PLANE, HFIELD, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX, MESH = range(8)
_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)  # MuJoCo's geom default
_PLANE_HALF = 10.0  # half extent (m) drawn for an infinite (size 0) plane
_PLANE_THICKNESS = 0.002  # m, drawn just below z = 0 of the plane's frame
_VISIBLE_GROUPS = 3  # MuJoCo's viewer shows geom groups 0, 1, 2 by default
_TEXROLE_RGB = 1  # mjtTextureRole: the colour texture of a material
WORLD_FRAME = "world"
FOCUS = "focus"  # world/focus: the tracked body's position (the 3D view's eye follows it)
# Primitive kinds (what both viewers can draw)
BOX_P, SPHERE_P, CYLINDER_P, MESH_P = "box", "sphere", "cylinder", "mesh"


def xyzw(quat_wxyz: np.ndarray) -> np.ndarray:
    """MuJoCo (w, x, y, z) -> Rerun/Foxglove (x, y, z, w); any leading shape [..., 4]."""
    return np.concatenate([quat_wxyz[..., 1:], quat_wxyz[..., :1]], axis=-1)


def entity_name(name: str, fallback: str) -> str:
    """A Rerun-safe path part: letters, digits, '_' and '-'; `fallback` for empty names."""
    clean = re.sub(r"[^A-Za-z0-9_\-]", "_", name or "")
    return clean or fallback


def _rotate(quat_wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    """v [3] rotated by a unit quaternion (w, x, y, z)."""
    w, u = float(quat_wxyz[0]), np.asarray(quat_wxyz[1:], np.float64)
    v = np.asarray(v, np.float64)
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


@dataclasses.dataclass(frozen=True)
class Geom:
    """One visible geom. pos [3], quat [4] (wxyz) in its body's frame; size [3] is MuJoCo's
    geom_size (half sizes / radius, half-length); rgba [4] in 0..1; mesh vertices [V, 3] and
    faces [F, 3] (geom frame) for meshes only."""

    name: str
    body: int
    kind: int
    pos: np.ndarray
    quat: np.ndarray
    size: np.ndarray
    rgba: np.ndarray
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class Primitive:
    """A drawable shape in its body's frame: pos [3], quat [4] (wxyz), size [3] full extents
    (box edges; sphere/ellipsoid diameters; cylinder diameters x, y and height z, axis along
    z, centred), rgba [4] in 0..1; vertices [V, 3] and faces [F, 3] for meshes."""

    body: str  # the body's entity name (= its frame id)
    name: str
    kind: str
    pos: np.ndarray
    quat: np.ndarray
    size: np.ndarray
    rgba: np.ndarray
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class Scene:
    """The visible geoms of a model and which bodies carry them.

    body_names [nbody] (entity names, unique); moving [M] ids of the bodies with visible geoms,
    excluding the world body (id 0), whose geoms never move; focus: the body the 3D view
    follows (the first moving child of the world: the torso, the cart, the arm).
    """

    body_names: list[str]
    geoms: list[Geom]
    moving: np.ndarray
    skipped: dict[str, int]  # geom kinds not drawn (height fields, SDFs) -> count
    focus: int = 1

    @classmethod
    def from_model(cls, model) -> Scene:
        names, seen = [], set()
        for b in range(model.nbody):
            name = entity_name(model.body(b).name, f"body{b}")
            if name in seen or name in (WORLD_FRAME, FOCUS) and b != 0:
                name = f"{name}_{b}"
            seen.add(name)
            names.append(name)
        names[0] = WORLD_FRAME
        geoms, skipped, used = [], {}, set()
        for g in range(model.ngeom):
            kind = int(model.geom_type[g])
            rgba = _geom_rgba(model, g)
            if model.geom_group[g] >= _VISIBLE_GROUPS or rgba[3] == 0:
                continue
            if kind not in (PLANE, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX, MESH):
                label = {HFIELD: "hfield"}.get(kind, f"type{kind}")
                skipped[label] = skipped.get(label, 0) + 1
                continue
            vertices = faces = None
            if kind == MESH:
                m = int(model.geom_dataid[g])
                v0, nv = int(model.mesh_vertadr[m]), int(model.mesh_vertnum[m])
                f0, nf = int(model.mesh_faceadr[m]), int(model.mesh_facenum[m])
                vertices = np.array(model.mesh_vert[v0:v0 + nv], np.float32)
                faces = np.array(model.mesh_face[f0:f0 + nf], np.uint32)
            body = int(model.geom_bodyid[g])
            geoms.append(Geom(entity_name(model.geom(g).name, f"geom{g}"), body, kind,
                              np.array(model.geom_pos[g], np.float32),
                              np.array(model.geom_quat[g], np.float32),
                              np.array(model.geom_size[g], np.float32), rgba, vertices, faces))
            used.add(body)
        # Geom names must be unique within their body's entity.
        counts: dict[tuple[int, str], int] = {}
        for i, geom in enumerate(geoms):
            key = (geom.body, geom.name)
            counts[key] = counts.get(key, 0) + 1
            if counts[key] > 1:
                geoms[i] = dataclasses.replace(geom, name=f"{geom.name}_{counts[key] - 1}")
        moving = np.array(sorted(used - {0}), np.int64)
        roots = [int(b) for b in moving if int(model.body_parentid[b]) == 0]
        focus = roots[0] if roots else (int(moving[0]) if len(moving) else 0)
        return cls(names, geoms, moving, skipped, focus)

    def body_path(self, body: int) -> str:
        return f"world/{self.body_names[body]}" if body else "world"

    def primitives(self) -> list[Primitive]:
        """Every geom as drawable primitives in its body's frame (a capsule gives three)."""
        out = []
        for g in self.geoms:
            body, s = self.body_names[g.body], np.asarray(g.size, np.float64)
            rgba = np.clip(g.rgba, 0, 1).astype(np.float32)

            def add(name, kind, size, pos=g.pos, quat=g.quat, vertices=None, faces=None,
                    body=body, rgba=rgba):
                out.append(Primitive(body, name, kind, np.asarray(pos, np.float32),
                                     np.asarray(quat, np.float32),
                                     np.asarray(size, np.float32), rgba, vertices, faces))

            if g.kind == PLANE:
                sx, sy = s[0] or _PLANE_HALF, s[1] or _PLANE_HALF
                down = _rotate(g.quat, [0, 0, -_PLANE_THICKNESS / 2])
                add(g.name, BOX_P, [2 * sx, 2 * sy, _PLANE_THICKNESS], pos=g.pos + down)
            elif g.kind == BOX:
                add(g.name, BOX_P, 2 * s)
            elif g.kind == SPHERE:
                add(g.name, SPHERE_P, [2 * s[0]] * 3)
            elif g.kind == ELLIPSOID:
                add(g.name, SPHERE_P, 2 * s)
            elif g.kind == CYLINDER:
                add(g.name, CYLINDER_P, [2 * s[0], 2 * s[0], 2 * s[1]])
            elif g.kind == CAPSULE:  # a cylinder and a sphere at each end, along the geom's z
                add(g.name, CYLINDER_P, [2 * s[0], 2 * s[0], 2 * s[1]])
                for end, sign in (("a", -1.0), ("b", 1.0)):
                    add(f"{g.name}_{end}", SPHERE_P, [2 * s[0]] * 3,
                        pos=g.pos + _rotate(g.quat, [0, 0, sign * s[1]]))
            else:  # MESH
                add(g.name, MESH_P, [1, 1, 1], vertices=g.vertices, faces=g.faces)
        return out

    def log_static(self, rec, focus_half: float = 1.0) -> None:
        """Logs every primitive once, as a static shape in its body's frame."""
        log_primitives(rec, self.primitives(), focus_half)

    def log_poses(self, rec, indexes: list, body_pos: np.ndarray, body_quat: np.ndarray) -> None:
        """Per-step world poses of the moving bodies: body_pos [T, nbody, 3], body_quat
        [T, nbody, 4] (wxyz); `indexes` are Rerun time columns of length T. Also the focus
        body's position alone on `world/focus`."""
        log_poses(rec, indexes, {self.body_names[int(b)]: int(b) for b in self.moving},
                  body_pos, body_quat, self.body_names[self.focus] if self.focus else None)

    # ------------------------------------------------------------------ Foxglove (MCAP)
    def scene_update(self, timestamp_ns: int = 0):
        """The scene as one `foxglove.SceneUpdate`: one frame-locked entity per body."""
        return scene_update(self.primitives(), timestamp_ns)

    def frame_transforms(self, timestamp_ns: int, pos: np.ndarray, quat: np.ndarray):
        """`foxglove.FrameTransforms` world -> each moving body at one step: pos [nbody, 3],
        quat [nbody, 4] (wxyz)."""
        from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms

        msg = FrameTransforms()
        q = xyzw(np.asarray(quat, np.float64))
        for b in self.moving:
            b = int(b)
            tr = msg.transforms.add()
            tr.timestamp.FromNanoseconds(timestamp_ns)
            tr.parent_frame_id, tr.child_frame_id = WORLD_FRAME, self.body_names[b]
            tr.translation.x, tr.translation.y, tr.translation.z = (float(v) for v in pos[b])
            r = tr.rotation
            r.x, r.y, r.z, r.w = (float(v) for v in q[b])
        return msg


def _geom_rgba(model, g: int) -> np.ndarray:
    """A geom's colour as MuJoCo draws it: its rgba, else its material's; a textured
    material (the suite's checkered floors) gets its texture's mean colour."""
    rgba = np.array(model.geom_rgba[g], np.float32)
    mat = int(model.geom_matid[g])
    if mat < 0 or not np.allclose(rgba, _DEFAULT_RGBA):  # MuJoCo's colour rule
        return rgba
    rgba = np.array(model.mat_rgba[mat], np.float32)
    texid = np.atleast_1d(model.mat_texid[mat])
    tex = int(texid[_TEXROLE_RGB] if texid.size > _TEXROLE_RGB else texid[0])
    if tex >= 0:
        n, adr = int(model.tex_nchannel[tex]), int(model.tex_adr[tex])
        size = int(model.tex_height[tex]) * int(model.tex_width[tex]) * n
        data = np.asarray(model.tex_data[adr:adr + size]).reshape(-1, n)
        rgba[:3] *= data[:, :3].mean(axis=0) / 255.0
    return rgba


# ---------------------------------------------------------------------- Rerun


def log_primitives(rec, primitives: list[Primitive], focus_half: float = 1.0) -> None:
    """Static shapes under world/<body>/<name>, each with its pose in the body's frame, and
    on world/focus two invisible points `focus_half` m from it along every axis: the 3D eye
    tracks an entity by its bounding box and stands 1.5 times its radius away
    (`ira/sinks/framing.py`), so this box is what frames the body."""
    import rerun as rr

    solid = rr.components.FillMode.Solid
    h = float(focus_half)
    rec.log(f"world/{FOCUS}", rr.Points3D([[-h, -h, -h], [h, h, h]], radii=[1e-4, 1e-4],
                                          colors=[[0, 0, 0, 0]] * 2), static=True)
    for p in primitives:
        path = f"world/{p.body}/{p.name}" if p.body != WORLD_FRAME else f"world/{p.name}"
        rec.log(path, rr.Transform3D(translation=p.pos, quaternion=xyzw(p.quat)), static=True)
        color = (p.rgba * 255).round().astype(np.uint8)
        if p.kind == BOX_P:
            shape = rr.Boxes3D(half_sizes=[p.size / 2], colors=[color], fill_mode=solid)
        elif p.kind == SPHERE_P:
            shape = rr.Ellipsoids3D(half_sizes=[p.size / 2], colors=[color], fill_mode=solid)
        elif p.kind == CYLINDER_P:
            shape = rr.Cylinders3D(lengths=[p.size[2]], radii=[p.size[0] / 2], colors=[color],
                                   fill_mode=solid)
        else:
            shape = rr.Mesh3D(vertex_positions=p.vertices, triangle_indices=p.faces,
                              albedo_factor=color)
        rec.log(path, shape, static=True)


def log_poses(rec, indexes: list, bodies: dict[str, int], body_pos: np.ndarray,
              body_quat: np.ndarray, focus: str | None) -> None:
    """body name -> column in body_pos [T, N, 3] / body_quat [T, N, 4] (wxyz), one
    `send_columns` per body; the focus body's translation again on world/focus."""
    import rerun as rr

    quat = xyzw(body_quat)
    for name, b in bodies.items():
        rec.send_columns(f"world/{name}", indexes=indexes,
                         columns=rr.Transform3D.columns(translation=body_pos[:, b],
                                                        quaternion=quat[:, b]))
    if focus is not None and focus in bodies:
        rec.send_columns(f"world/{FOCUS}", indexes=indexes, columns=rr.Transform3D.columns(
            translation=body_pos[:, bodies[focus]]))


# ---------------------------------------------------------------------- Foxglove


def scene_update(primitives: list[Primitive], timestamp_ns: int = 0):
    """One `foxglove.SceneUpdate`: an entity per body (id and frame_id = the body's name,
    frame-locked), its primitives at their poses in the body's frame."""
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    msg, entities = SceneUpdate(), {}
    for p in primitives:
        e = entities.get(p.body)
        if e is None:
            e = entities[p.body] = msg.entities.add()
            e.timestamp.FromNanoseconds(timestamp_ns)
            e.id = e.frame_id = p.body
            e.frame_locked = True
        if p.kind == BOX_P:
            prim = e.cubes.add()
        elif p.kind == SPHERE_P:
            prim = e.spheres.add()
        elif p.kind == CYLINDER_P:
            prim = e.cylinders.add()
            prim.bottom_scale = prim.top_scale = 1.0
        else:
            prim = e.triangles.add()
            for v in np.asarray(p.vertices, np.float64):
                pt = prim.points.add()
                pt.x, pt.y, pt.z = (float(c) for c in v)
            prim.indices.extend(int(i) for i in np.asarray(p.faces).reshape(-1))
        pose = prim.pose
        pose.position.x, pose.position.y, pose.position.z = (float(v) for v in p.pos)
        o = pose.orientation
        o.x, o.y, o.z, o.w = (float(v) for v in xyzw(np.asarray(p.quat, np.float64)))
        if p.kind != MESH_P:
            prim.size.x, prim.size.y, prim.size.z = (float(v) for v in p.size)
        c = prim.color
        c.r, c.g, c.b, c.a = (float(v) for v in p.rgba)
        e.metadata.add(key=f"primitive:{len(e.metadata)}", value=f"{p.kind}:{p.name}")
    return msg


def primitives_from_scene_update(msg) -> list[Primitive]:
    """The primitives of a `foxglove.SceneUpdate` (as `scene_update` writes it)."""
    out = []
    for e in msg.entities:
        names = [kv.value.split(":", 1)[1] for kv in e.metadata
                 if kv.key.startswith("primitive:")]
        by_kind = {BOX_P: list(e.cubes), SPHERE_P: list(e.spheres),
                   CYLINDER_P: list(e.cylinders), MESH_P: list(e.triangles)}
        kinds = [kv.value.split(":", 1)[0] for kv in e.metadata
                 if kv.key.startswith("primitive:")]
        if len(kinds) != sum(len(v) for v in by_kind.values()):  # not ours: name them
            kinds = [k for k, prims in by_kind.items() for _ in prims]
            names = [f"{k}{i}" for i, k in enumerate(kinds)]
        taken = {k: 0 for k in by_kind}
        for kind, name in zip(kinds, names):
            prim = by_kind[kind][taken[kind]]
            taken[kind] += 1
            o, pp = prim.pose.orientation, prim.pose.position
            quat = np.array([o.w, o.x, o.y, o.z], np.float32)
            if not quat.any():
                quat[0] = 1.0  # an unset orientation is the identity
            c = prim.color
            vertices = faces = None
            size = np.ones(3, np.float32)
            if kind == MESH_P:
                vertices = np.array([[p.x, p.y, p.z] for p in prim.points], np.float32)
                faces = np.array(prim.indices, np.uint32).reshape(-1, 3)
            else:
                size = np.array([prim.size.x, prim.size.y, prim.size.z], np.float32)
            out.append(Primitive(e.frame_id or e.id, name, kind,
                                 np.array([pp.x, pp.y, pp.z], np.float32), quat, size,
                                 np.array([c.r, c.g, c.b, c.a], np.float32), vertices, faces))
    return out
