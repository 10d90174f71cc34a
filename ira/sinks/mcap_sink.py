"""MCAP sink: one file per recorded evaluation episode, `<workdir>/mcap/eval-<step>-<i>.mcap`.

Protobuf messages (schemas as FileDescriptorSets), which Foxglove and Rerun both decode.
For a T-step episode, T messages on each per-step topic:

  /obs         ira.Observation  {t, obs [O]}
  /action      ira.Action       {t, action [A]}
  /reward      ira.Reward       {t, reward, discount, mc_return}
  /q           ira.QValues      {t, q [E], and for E > 1: min_q}   (online critics at
                                 (s_t, a_t); one critic, DDPG's or PPO's V: no minimum)
  /neighbours  ira.Neighbours   {t, actions [K] x {values [A]}, distances [K], and for
                                 K > 1: target_q [K], opt, sub}   (only when retrieving)
  /tf          foxglove.FrameTransforms   world -> every moving body     (with the 3D scene)

and once per episode or per rendered frame:

  /scene       foxglove.SceneUpdate       one frame-locked entity per body, its primitives
                                          at the geoms' poses in the body's frame (t = 0)
  /camera      foxglove.CompressedImage   JPEG frames, spread over the episode

Foxglove shows the camera, plots any field (`/obs.obs[:]`) and the 3D scene (SceneUpdate
moved by the transforms); Rerun decodes the camera into an image, the transforms into
Transform3Ds and the ira.* messages into queryable fields, but does not draw SceneUpdates:
`tools/replay_mcap.py rerun` rebuilds the whole 3D scene from them. Topic and field names
have no dots (Foxglove reads `.` as a path separator). Log and publish times are simulator
time within the episode (t * frames_per_step * control_timestep), so episodes line up. Two
metadata records, `run` (config, seed, commit, package versions, ...) and `episode` (step,
frame, update, index, length, return, frames, timing, encoding), come first, so a truncated
file still says what it should have held. Chunks are small and each file is written in one
go: a killed run loses at most the episode in flight, and `read_file` recovers every
complete chunk of that file. Files written before (JSON messages, `jsonschema` schemas, no
3D) are read the same way.
"""

from __future__ import annotations

import base64
import dataclasses
import errno
import glob
import json
import os
import re
import struct
from typing import Any

import numpy as np

from ira.configlib import ConfigError
from ira.logger import Clock, EpisodeRecord, Sink

PROFILE = "ira"
MAGIC = b"\x89MCAP0\r\n"
_NAME = re.compile(r"eval-(\d{9})-(\d{2,})\.mcap$")
STEP_TOPICS = ("/obs", "/action", "/reward", "/q", "/neighbours", "/tf")
REQUIRED_TOPICS = ("/obs", "/action", "/reward", "/q")  # every episode file has these
_OPTIONAL_STEP_TOPICS = ("/neighbours", "/tf")


class UnwritableDirError(ConfigError):
    """The mcap/ directory cannot be written: one line from `ira.main`, exit status 2."""


def file_name(step: int, index: int) -> str:
    return f"eval-{step:09d}-{index:02d}.mcap"


def episode_files(directory: str) -> list[str]:
    """The episode files under `directory`, oldest first (names sort chronologically)."""
    paths = glob.glob(os.path.join(directory, "eval-*.mcap"))
    return sorted(p for p in paths if _NAME.search(os.path.basename(p)))


# ---------------------------------------------------------------------- schemas

_IRA_FIELDS = {  # message -> [(field, type, repeated)]; types: u32, f64, i32, or a message
    "Vector": [("values", "f64", True)],
    "Observation": [("t", "u32", False), ("obs", "f64", True)],
    "Action": [("t", "u32", False), ("action", "f64", True)],
    "Reward": [("t", "u32", False), ("reward", "f64", False), ("discount", "f64", False),
               ("mc_return", "f64", False)],
    "QValues": [("t", "u32", False), ("q", "f64", True), ("min_q", "f64", False)],
    "Neighbours": [("t", "u32", False), ("actions", "Vector", True),
                   ("distances", "f64", True), ("target_q", "f64", True),
                   ("opt", "i32", False), ("sub", "i32", False)],
}
# Fields with presence (proto3 `optional`): absent, not 0, when not written. min_q: only
# over two or more critics (files before issue 43's change have it always, as a plain field).
_PRESENCE = {("QValues", "min_q")}
IRA_TOPICS = {"/obs": "Observation", "/action": "Action", "/reward": "Reward",
              "/q": "QValues", "/neighbours": "Neighbours"}
_CACHE: dict[str, Any] = {}


def ira_proto():
    """(FileDescriptorSet bytes, {name: message class}) of the ira.* messages (proto3)."""
    if "ira" not in _CACHE:
        from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

        F = descriptor_pb2.FieldDescriptorProto
        types = {"u32": F.TYPE_UINT32, "f64": F.TYPE_DOUBLE, "i32": F.TYPE_INT32}
        f = descriptor_pb2.FileDescriptorProto(name="ira/episode.proto", package="ira",
                                               syntax="proto3")
        for name, fields in _IRA_FIELDS.items():
            m = f.message_type.add(name=name)
            for number, (field, kind, repeated) in enumerate(fields, start=1):
                fd = m.field.add(name=field, number=number,
                                 label=F.LABEL_REPEATED if repeated else F.LABEL_OPTIONAL)
                if (name, field) in _PRESENCE:  # a synthetic one-field oneof, as protoc
                    fd.proto3_optional = True
                    fd.oneof_index = len(m.oneof_decl)
                    m.oneof_decl.add(name=f"_{field}")
                if kind in types:
                    fd.type = types[kind]
                else:
                    fd.type, fd.type_name = F.TYPE_MESSAGE, f".ira.{kind}"
        pool = descriptor_pool.DescriptorPool()
        pool.Add(f)
        classes = {name: message_factory.GetMessageClass(pool.FindMessageTypeByName(
            f"ira.{name}")) for name in _IRA_FIELDS}
        fds = descriptor_pb2.FileDescriptorSet(file=[f])
        _CACHE["ira"] = (fds.SerializeToString(), classes)
    return _CACHE["ira"]


def foxglove_schema(message_class) -> bytes:
    """The FileDescriptorSet (with dependencies) of a Foxglove protobuf message."""
    from mcap_protobuf.schema import build_file_descriptor_set

    return build_file_descriptor_set(message_class).SerializeToString()


# ---------------------------------------------------------------------- writing


class McapSink(Sink):
    def __init__(self, workdir: str, chunk_size: int, compression: str, jpeg_quality: int,
                 context, run_metadata: dict[str, str], directory: str | None = None):
        """context: an object whose `.control_timestep` (seconds per frame) is known by the
        time an episode arrives, and whose `.scene` (a `scene.Scene` or None) describes the
        model (the evaluation hooks); run_metadata: str -> str; directory: write the files
        there instead of <workdir>/mcap (tools/evaluate.py).

        Raises UnwritableDirError when mcap/ cannot be created or written (checked here, at
        start-up, not at the first evaluation), OSError(ENOSPC) on a full disk."""
        self.dir = directory or os.path.join(workdir, "mcap")
        check_writable(self.dir)
        self.chunk_size, self.compression = chunk_size, compression
        self.jpeg_quality = jpeg_quality
        self.context = context
        self.run_metadata = run_metadata
        existing = episode_files(self.dir)
        self.last = os.path.basename(existing[-1]) if existing else None

    def episode(self, clock: Clock, record: EpisodeRecord) -> None:
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
        from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
        from mcap.writer import CompressionType, Writer

        from ira.sinks.media import encode_jpeg

        dt = self.context.control_timestep
        if dt is None:
            raise RuntimeError("McapSink got an episode before the evaluation hooks knew the "
                               "control timestep")
        scene = getattr(self.context, "scene", None) if record.body_pos is not None else None
        name = file_name(clock.step, record.index)
        T, fps = record.length, record.frames_per_step
        ns = [round(t * fps * dt * 1e9) for t in range(T)]
        ira_set, M = ira_proto()
        with open(os.path.join(self.dir, name), "wb") as f:
            w = Writer(f, chunk_size=self.chunk_size,
                       compression=CompressionType[self.compression.upper()])
            w.start(profile=PROFILE)
            w.add_metadata("run", self.run_metadata)
            meta = {"step": str(clock.step), "frame": str(clock.frame),
                    "update": str(clock.update), "index": str(record.index), "length": str(T),
                    "return": repr(record.total_return), "frames_per_step": str(fps),
                    "control_timestep": repr(dt), "frames": str(len(record.images)),
                    "encoding": "protobuf"}
            if scene is not None:
                meta["focus"] = scene.body_names[scene.focus] if scene.focus else ""
            w.add_metadata("episode", meta)
            channels = {}
            for topic, kind in IRA_TOPICS.items():
                if topic == "/neighbours" and record.neighbours is None:
                    continue
                sid = w.register_schema(f"ira.{kind}", "protobuf", ira_set)
                channels[topic] = w.register_channel(topic, "protobuf", sid)
            extra = [("/camera", CompressedImage, bool(record.images)),
                     ("/scene", SceneUpdate, scene is not None),
                     ("/tf", FrameTransforms, scene is not None)]
            for topic, cls, wanted in extra:
                if wanted:
                    sid = w.register_schema(cls.DESCRIPTOR.full_name, "protobuf",
                                            foxglove_schema(cls))
                    channels[topic] = w.register_channel(topic, "protobuf", sid)

            def put(topic: str, t: int, time_ns: int, message) -> None:
                w.add_message(channels[topic], log_time=time_ns, publish_time=time_ns,
                              sequence=t, data=message.SerializeToString())

            if scene is not None:
                put("/scene", 0, 0, scene.scene_update(0))
            opt, sub = record.neighbour_opt, record.neighbour_sub
            images = dict(record.images)
            for t in range(T):
                if t in images:
                    msg = CompressedImage(frame_id="camera", format="jpeg",
                                          data=encode_jpeg(images[t], self.jpeg_quality))
                    msg.timestamp.FromNanoseconds(ns[t])
                    put("/camera", t, ns[t], msg)
                put("/obs", t, ns[t], M["Observation"](t=t, obs=record.obs[t].tolist()))
                put("/action", t, ns[t], M["Action"](t=t, action=record.action[t].tolist()))
                put("/reward", t, ns[t], M["Reward"](
                    t=t, reward=float(record.reward[t]), discount=float(record.discount[t]),
                    mc_return=float(record.mc_return[t])))
                q = record.q[t]
                msg = M["QValues"](t=t, q=q.tolist())
                if len(q) > 1:  # one critic (DDPG; PPO's V) has no minimum over critics
                    msg.min_q = float(q.min())
                put("/q", t, ns[t], msg)
                if record.neighbours is not None:
                    msg = M["Neighbours"](t=t, distances=record.distances[t].tolist())
                    for a in record.neighbours[t]:
                        msg.actions.add(values=a.tolist())
                    if record.neighbour_q is not None:
                        msg.target_q.extend(record.neighbour_q[t].tolist())
                        msg.opt, msg.sub = int(opt[t]), int(sub[t])
                    put("/neighbours", t, ns[t], msg)
                if scene is not None:
                    put("/tf", t, ns[t], scene.frame_transforms(
                        ns[t], record.body_pos[t], record.body_quat[t]))
            w.finish()
        self.last = name

    def position(self) -> dict[str, Any]:
        return {"last": self.last}

    def truncate(self, position: dict[str, Any]) -> None:
        """Deletes the episode files written after the checkpoint."""
        last = position["last"]
        for path in episode_files(self.dir):
            if last is None or os.path.basename(path) > last:
                os.remove(path)
        self.last = last


def check_writable(directory: str) -> None:
    """Creates `directory` if needed and writes (and removes) a probe file in it: a
    read-only or misplaced mcap/ fails at start-up with one line instead of at the first
    evaluation with a traceback. A full disk stays an OSError(ENOSPC) (exit 4)."""
    probe = os.path.join(directory, f".write-test-{os.getpid()}")
    try:
        os.makedirs(directory, exist_ok=True)
        with open(probe, "w") as f:
            f.write("ok")
        os.remove(probe)
    except OSError as e:
        if e.errno == errno.ENOSPC:
            raise
        raise UnwritableDirError(
            f"cannot write MCAP episodes to {directory} ({e.strerror}): make it a writable "
            "directory, or turn MCAP off with --config.logging.mcap.enabled=False") from None


# ---------------------------------------------------------------------- reading


class NotMcapError(ValueError):
    """A path that is missing, empty, or not an MCAP file."""


class IncompleteEpisodeError(NotMcapError):
    """An episode file cut short before the channels a command needs were written."""


@dataclasses.dataclass
class EpisodeFile:
    """What `read_file` recovered from one episode file.

    messages: topic -> list of (log_time ns, sequence = step t, message), in file order; a
    message is a dict with the fields of the ira.* schemas (the same for JSON and protobuf
    files), `{"data": bytes, "format": str}` on /camera, and the decoded protobuf message
    itself on /scene and /tf. schemas: topic -> schema name; encodings: topic -> message
    encoding ("json" in files written before protobuf); truncated: None for a complete
    file, else why reading stopped ("cut short after N bytes" where the file ends early,
    "damaged at about byte N of M" where unreadable bytes follow); chunks: complete chunks
    read.
    """

    path: str
    run: dict[str, str]
    episode: dict[str, str]
    messages: dict[str, list[tuple[int, int, Any]]]
    schemas: dict[str, str]
    encodings: dict[str, str] = dataclasses.field(default_factory=dict)
    truncated: str | None = None
    chunks: int = 0

    @property
    def length(self) -> int:
        """Steps recorded (complete messages on /obs)."""
        return len(self.messages.get("/obs", []))

    @property
    def complete_steps(self) -> int:
        """Steps 0..n-1 present on every per-step topic (a cut may fall inside a step)."""
        return min(len(self.messages.get(t, [])) for t in STEP_TOPICS
                   if t in self.schemas or t not in _OPTIONAL_STEP_TOPICS)

    @property
    def expected_length(self) -> int | None:
        return int(self.episode["length"]) if "length" in self.episode else None

    @property
    def total_return(self) -> float:
        return float(sum(m["reward"] for _, _, m in self.messages.get("/reward", [])))

    def require(self, topics=REQUIRED_TOPICS) -> None:
        """Raises IncompleteEpisodeError (one line) naming the topics that have no channel."""
        missing = [t for t in topics if t not in self.schemas]
        if missing:
            why = f"it was {self.truncated}" if self.truncated else "it is not an episode file"
            raise IncompleteEpisodeError(
                f"{self.path} has no {', '.join(missing)} channel{'s' * (len(missing) > 1)} "
                f"({why}, before they were written): nothing to read there; "
                "`replay_mcap.py list` shows what it holds")

    def time_range(self) -> tuple[int, int] | None:
        """(first, last) log time in ns over every topic."""
        times = [t for msgs in self.messages.values() for t, _, _ in msgs]
        return (min(times), max(times)) if times else None

    def lost(self) -> str | None:
        """What a truncated file misses, from its `episode` metadata (None if complete)."""
        if self.truncated is None:
            return None
        n = self.expected_length
        if n is None:
            return "the episode metadata and every message (nothing complete was written)"
        got = {topic: len(msgs) for topic, msgs in self.messages.items()}
        expected = [t for t in STEP_TOPICS if t in self.schemas] or list(REQUIRED_TOPICS)
        missing = [f"{topic} {n - got.get(topic, 0)} of {n}" for topic in expected
                   if got.get(topic, 0) < n]
        frames = int(self.episode.get("frames", 0))
        if got.get("/camera", 0) < frames:
            missing.append(f"/camera {frames - got.get('/camera', 0)} of {frames}")
        return "messages lost: " + (", ".join(missing) if missing else "none") + \
            "; and the file's summary/index"


def _ira_dict(msg) -> dict[str, Any]:
    """An ira.* protobuf message as the dict the JSON files held."""
    out = {}
    for field in msg.DESCRIPTOR.fields:
        if field.has_presence and field.message_type is None and \
                not msg.HasField(field.name):
            continue  # min_q of one critic: not written
        value = getattr(msg, field.name)
        if field.message_type is not None:  # repeated ira.Vector
            value = [list(v.values) for v in value]
        elif field.is_repeated:
            value = list(value)
        out[field.name] = value
    if msg.DESCRIPTOR.name == "Neighbours" and not out["target_q"]:
        for key in ("target_q", "opt", "sub"):  # K = 1: no ranking was written
            del out[key]
    return out


def predicted_q(message: dict[str, Any]) -> float:
    """A /q message's predicted value: min_q over the critics, or the one critic's Q (DDPG)
    or V (PPO), whose messages have no min_q (files before issue 43's change: min_q = q)."""
    return message["min_q"] if "min_q" in message else min(message["q"])


def _decoder(topic: str, encoding: str, schema) -> Any:
    """bytes -> message, for one channel (JSON or protobuf)."""
    if encoding == "json":
        if topic == "/camera":
            def camera(data: bytes) -> dict:
                m = json.loads(data)
                return {**m, "data": base64.b64decode(m["data"])}
            return camera
        return json.loads
    if encoding != "protobuf" or schema is None:
        return lambda data: data
    from mcap_protobuf.decoder import DecoderFactory

    decode = DecoderFactory().decoder_for("protobuf", schema)
    if decode is None:
        return lambda data: data
    if schema.name.startswith("ira."):
        return lambda data: _ira_dict(decode(data))
    if schema.name == "foxglove.CompressedImage":
        def image(data: bytes) -> dict:
            m = decode(data)
            return {"data": bytes(m.data), "format": m.format,
                    "timestamp_ns": m.timestamp.ToNanoseconds()}
        return image
    return decode


def read_file(path: str) -> EpisodeFile:
    """Reads an episode file front to back, recovering every complete chunk of a file that
    was cut short. Raises NotMcapError (one line) for a missing, empty or non-MCAP file."""
    from mcap import exceptions, records
    from mcap.stream_reader import StreamReader, breakup_chunk

    if not os.path.exists(path):
        raise NotMcapError(f"{path}: no such file")
    if os.path.isdir(path):
        raise NotMcapError(f"{path} is a directory, not an MCAP file")
    size = os.path.getsize(path)
    if size == 0:
        raise NotMcapError(f"{path} is empty (0 bytes): not an MCAP file")
    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise NotMcapError(f"{path} is not an MCAP file (it does not start with the MCAP "
                               "magic bytes)")
    out = EpisodeFile(path, {}, {}, {}, {})
    channels: dict[int, tuple[str, Any]] = {}  # channel id -> (topic, decoder)
    schemas: dict[int, Any] = {}

    def records_of(stream):  # top-level records, with each chunk's records after it
        for rec in stream:
            yield rec
            if isinstance(rec, records.Chunk):
                yield from breakup_chunk(rec, validate_crc=True)

    with open(path, "rb") as f:
        try:
            for rec in records_of(StreamReader(f, emit_chunks=True, validate_crcs=True).records):
                if isinstance(rec, records.Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, records.Channel):
                    schema = schemas.get(rec.schema_id)
                    channels[rec.id] = (rec.topic, _decoder(rec.topic, rec.message_encoding,
                                                            schema))
                    out.schemas[rec.topic] = schema.name if schema is not None else ""
                    out.encodings[rec.topic] = rec.message_encoding
                    out.messages.setdefault(rec.topic, [])
                elif isinstance(rec, records.Message):
                    topic, decode = channels[rec.channel_id]
                    out.messages[topic].append((rec.log_time, rec.sequence, decode(rec.data)))
                elif isinstance(rec, records.Metadata):
                    if rec.name in ("run", "episode"):
                        setattr(out, rec.name, dict(rec.metadata))
                elif isinstance(rec, records.Chunk):
                    out.chunks += 1
                elif isinstance(rec, records.DataEnd):
                    break  # the summary section only repeats what was read
        except (exceptions.McapError, EOFError, ValueError, struct.error) as e:
            detail = f"{type(e).__name__}{': ' + str(e) if str(e) else ''}"
            at = f.tell()  # where the reader stopped: the end of a cut file, or before it
            if at < size:  # bytes follow that could not be read: overwritten, not cut
                out.truncated = f"damaged at about byte {at} of {size} ({detail})"
            else:
                out.truncated = f"cut short after {size} bytes ({detail})"
    return out


@dataclasses.dataclass(frozen=True)
class ReplayScene:
    """The 3D scene of an episode file, for `RerunSink(scene_source=...)`: primitives from
    its SceneUpdate; body_names[b] is column b of the record's body_pos/body_quat."""

    primitives: list
    body_names: list[str]
    focus: str | None


def to_record(ep: EpisodeFile) -> tuple[Clock, EpisodeRecord, ReplayScene | None]:
    """Rebuilds the (clock, EpisodeRecord) an episode file was written from (the complete
    steps only; images decoded to [H, W, 3] uint8), and its 3D scene when the file has one
    (body poses from /tf, shapes from /scene). Raises IncompleteEpisodeError when a
    per-step topic has no channel at all."""
    import io

    from PIL import Image

    from ira.sinks.scene import primitives_from_scene_update

    ep.require()
    n = ep.complete_steps
    msgs = {topic: [m for _, _, m in ep.messages[topic]][:n] for topic in ep.messages}
    rec = EpisodeRecord(
        index=int(ep.episode.get("index", 0)),
        obs=np.array([m["obs"] for m in msgs["/obs"]], np.float32),
        action=np.array([m["action"] for m in msgs["/action"]], np.float32),
        reward=np.array([m["reward"] for m in msgs["/reward"]], np.float32),
        discount=np.array([m["discount"] for m in msgs["/reward"]], np.float32),
        q=np.array([m["q"] for m in msgs["/q"]], np.float32),
        mc_return=np.array([m["mc_return"] for m in msgs["/reward"]], np.float32),
        frames_per_step=int(ep.episode.get("frames_per_step", 1)))
    nb = msgs.get("/neighbours", [])[:n]
    if len(nb) == n and n:
        rec.neighbours = np.array([m["actions"] for m in nb], np.float32)
        rec.distances = np.array([m["distances"] for m in nb], np.float32)
        if "target_q" in nb[0]:
            rec.neighbour_q = np.array([m["target_q"] for m in nb], np.float32)
            rec.neighbour_opt = np.array([m["opt"] for m in nb], np.int64)
            rec.neighbour_sub = np.array([m["sub"] for m in nb], np.int64)
    for _, t, m in ep.messages.get("/camera", []):
        if t < n:
            image = Image.open(io.BytesIO(m["data"]))
            rec.images.append((t, np.asarray(image.convert("RGB"))))
    scene = None
    tf, updates = msgs.get("/tf", []), ep.messages.get("/scene", [])
    if n and len(tf) == n and updates:
        names = ["world"] + [tr.child_frame_id for tr in tf[0].transforms]
        column = {name: b for b, name in enumerate(names)}
        pos = np.zeros((n, len(names), 3), np.float32)
        quat = np.zeros((n, len(names), 4), np.float32)
        quat[..., 0] = 1.0  # wxyz identity for the world
        for t, m in enumerate(tf):
            for tr in m.transforms:
                b = column[tr.child_frame_id]
                pos[t, b] = (tr.translation.x, tr.translation.y, tr.translation.z)
                r = tr.rotation
                quat[t, b] = (r.w, r.x, r.y, r.z)
        rec.body_pos, rec.body_quat = pos, quat
        scene = ReplayScene(primitives_from_scene_update(updates[0][2]), names,
                            ep.episode.get("focus") or None)
    clock = Clock(int(ep.episode.get("step", 0)), int(ep.episode.get("frame", 0)),
                  int(ep.episode.get("update", 0)))
    return clock, rec, scene
