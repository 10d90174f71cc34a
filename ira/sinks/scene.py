"""The 3D scene of an evaluation episode, from the physics itself (no pixels).

`Scene.from_model(model)` reads the visible geoms of a MuJoCo model once: type, size, pose
in its body's frame, colour, and mesh data. The Rerun sink logs them as static shapes under
`world/<body>/<geom>` and afterwards only one transform per moving body and step under
`world/<body>`, so orbiting the robot in the viewer costs a few floats per body and step.

Conventions: MuJoCo quaternions are (w, x, y, z), Rerun's are (x, y, z, w) — `xyzw()`
converts. Body poses are world-frame (`data.xpos`, `data.xquat`), so the body entities sit
side by side under `world/`, not nested along the kinematic tree.
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np

# mjtGeom values
PLANE, HFIELD, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX, MESH = range(8)
_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)  # MuJoCo's geom default
_PLANE_HALF = 10.0  # half extent (m) drawn for an infinite (size 0) plane
_VISIBLE_GROUPS = 3  # MuJoCo's viewer shows geom groups 0, 1, 2 by default


def xyzw(quat_wxyz: np.ndarray) -> np.ndarray:
    """MuJoCo (w, x, y, z) -> Rerun (x, y, z, w); any leading shape [..., 4]."""
    return np.concatenate([quat_wxyz[..., 1:], quat_wxyz[..., :1]], axis=-1)


def entity_name(name: str, fallback: str) -> str:
    """A Rerun-safe path part: letters, digits, '_' and '-'; `fallback` for empty names."""
    clean = re.sub(r"[^A-Za-z0-9_\-]", "_", name or "")
    return clean or fallback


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
class Scene:
    """The visible geoms of a model and which bodies carry them.

    body_names [nbody] (entity names, unique); moving [M] ids of the bodies with visible geoms,
    excluding the world body (id 0), whose geoms never move.
    """

    body_names: list[str]
    geoms: list[Geom]
    moving: np.ndarray
    skipped: dict[str, int]  # geom kinds not drawn (height fields, SDFs) -> count

    @classmethod
    def from_model(cls, model) -> Scene:
        names, seen = [], set()
        for b in range(model.nbody):
            name = entity_name(model.body(b).name, f"body{b}")
            if name in seen:
                name = f"{name}_{b}"
            seen.add(name)
            names.append(name)
        geoms, skipped, used = [], {}, set()
        for g in range(model.ngeom):
            kind = int(model.geom_type[g])
            rgba = np.array(model.geom_rgba[g], np.float32)
            mat = int(model.geom_matid[g])
            if mat >= 0 and np.allclose(rgba, _DEFAULT_RGBA):  # MuJoCo's colour rule
                rgba = np.array(model.mat_rgba[mat], np.float32)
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
        return cls(names, geoms, moving, skipped)

    def body_path(self, body: int) -> str:
        return f"world/{self.body_names[body]}"

    def log_static(self, rec) -> None:
        """Logs every geom once, as a static shape in its body's frame."""
        import rerun as rr

        solid = rr.components.FillMode.Solid
        for geom in self.geoms:
            path = f"{self.body_path(geom.body)}/{geom.name}"
            rec.log(path, rr.Transform3D(translation=geom.pos, quaternion=xyzw(geom.quat)),
                    static=True)
            color = (np.clip(geom.rgba, 0, 1) * 255).astype(np.uint8)
            s = geom.size
            if geom.kind == PLANE:
                half = [s[0] or _PLANE_HALF, s[1] or _PLANE_HALF, 1e-3]
                shape = rr.Boxes3D(half_sizes=[half], centers=[[0, 0, -1e-3]], colors=[color],
                                   fill_mode=solid)
            elif geom.kind == BOX:
                shape = rr.Boxes3D(half_sizes=[s], colors=[color], fill_mode=solid)
            elif geom.kind == SPHERE:
                shape = rr.Ellipsoids3D(half_sizes=[[s[0]] * 3], colors=[color], fill_mode=solid)
            elif geom.kind == ELLIPSOID:
                shape = rr.Ellipsoids3D(half_sizes=[s], colors=[color], fill_mode=solid)
            elif geom.kind == CAPSULE:  # Rerun's runs from z=0 to z=length
                shape = rr.Capsules3D(lengths=[2 * s[1]], radii=[s[0]],
                                      translations=[[0, 0, -s[1]]], colors=[color])
            elif geom.kind == CYLINDER:  # centred, like MuJoCo's
                shape = rr.Cylinders3D(lengths=[2 * s[1]], radii=[s[0]], colors=[color],
                                       fill_mode=solid)
            else:  # MESH
                shape = rr.Mesh3D(vertex_positions=geom.vertices, triangle_indices=geom.faces,
                                  albedo_factor=color)
            rec.log(path, shape, static=True)

    def log_poses(self, rec, indexes: list, body_pos: np.ndarray, body_quat: np.ndarray) -> None:
        """Per-step world poses of the moving bodies: body_pos [T, nbody, 3], body_quat
        [T, nbody, 4] (wxyz); `indexes` are Rerun time columns of length T."""
        import rerun as rr

        quat = xyzw(body_quat)
        for b in self.moving:
            rec.send_columns(self.body_path(int(b)), indexes=indexes,
                             columns=rr.Transform3D.columns(translation=body_pos[:, b],
                                                            quaternion=quat[:, b]))
