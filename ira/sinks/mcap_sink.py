"""MCAP sink: one file per recorded evaluation episode, `<workdir>/mcap/eval-<step>-<i>.mcap`.

Each file holds, for a T-step episode, T messages on each per-step topic and one per
rendered frame on `/camera`:

  /obs         ira.Observation  {t, obs [O]}
  /action      ira.Action       {t, action [A]}
  /reward      ira.Reward       {t, reward, discount, mc_return}
  /q           ira.QValues      {t, q [E], q1 .. qE, min_q}        (online critics at (s_t, a_t))
  /neighbours  ira.Neighbours   {t, actions [K][A], distances [K], and for K > 1:
                                 target_q [K], opt, sub}           (only when retrieving)
  /camera      foxglove.CompressedImage {timestamp {sec, nsec}, frame_id, data (base64), format}

JSON messages with `jsonschema` schemas; topic and field names have no dots (Foxglove reads
`.` as a path separator) and vectors are lists, so `/obs.obs[:]` plots every dimension.
Log and publish times are simulator time within the episode (t * frames_per_step *
control_timestep), so episodes line up. Two metadata records, `run` (config, seed,
commit, package versions, ...) and `episode` (step, frame, update, index, length, return,
frames, timing), come first, so a truncated file still says what it should have held.
Chunks are small and each file is written in one go: a killed run loses at most the
episode in flight, and `read_file` recovers every complete chunk of that file.
"""

from __future__ import annotations

import base64
import dataclasses
import glob
import json
import os
import re
import struct
from typing import Any

import numpy as np

from ira.logger import Clock, EpisodeRecord, Sink

PROFILE = "ira"
MAGIC = b"\x89MCAP0\r\n"
_NAME = re.compile(r"eval-(\d{9})-(\d{2,})\.mcap$")


def _schema(title: str, properties: dict[str, Any]) -> bytes:
    return json.dumps({"type": "object", "title": title, "properties": properties}).encode()


_NUM = {"type": "number"}
_INT = {"type": "integer"}
_VEC = {"type": "array", "items": _NUM}

SCHEMAS: dict[str, tuple[str, bytes]] = {  # topic -> (schema name, JSON schema)
    "/obs": ("ira.Observation", _schema("observation s_t", {"t": _INT, "obs": _VEC})),
    "/action": ("ira.Action", _schema("action a_t in [-1, 1]", {"t": _INT, "action": _VEC})),
    "/reward": ("ira.Reward", _schema("reward, discount and discounted MC return from t", {
        "t": _INT, "reward": _NUM, "discount": _NUM, "mc_return": _NUM})),
    "/q": ("ira.QValues", json.dumps({
        "type": "object", "title": "online critics at (s_t, a_t)",
        "properties": {"t": _INT, "q": _VEC, "min_q": _NUM},
        "patternProperties": {"^q[0-9]+$": _NUM}}).encode()),
    "/neighbours": ("ira.Neighbours", _schema(
        "the k explored actions nearest pi(s_t), nearest first; opt/sub index them", {
            "t": _INT, "actions": {"type": "array", "items": _VEC}, "distances": _VEC,
            "target_q": _VEC, "opt": _INT, "sub": _INT})),
    "/camera": ("foxglove.CompressedImage", _schema("foxglove.CompressedImage", {
        "timestamp": {"type": "object", "properties": {"sec": _INT, "nsec": _INT}},
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"}})),
}
STEP_TOPICS = ("/obs", "/action", "/reward", "/q", "/neighbours")


def file_name(step: int, index: int) -> str:
    return f"eval-{step:09d}-{index:02d}.mcap"


def episode_files(directory: str) -> list[str]:
    """The episode files under `directory`, oldest first (names sort chronologically)."""
    paths = glob.glob(os.path.join(directory, "eval-*.mcap"))
    return sorted(p for p in paths if _NAME.search(os.path.basename(p)))


def opt_sub(neighbour_q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices of a_opt and a_sub from target-Q [..., K] (the learner's own ranking)."""
    import torch

    from ira.losses import rank_neighbours

    q = torch.from_numpy(np.asarray(neighbour_q, np.float32))
    flat = q.reshape(-1, q.shape[-1])
    opt, sub = rank_neighbours(flat)
    return opt.view(q.shape[:-1]).numpy(), sub.view(q.shape[:-1]).numpy()


def _floats(a: np.ndarray) -> list:
    return np.asarray(a, np.float64).tolist()


class McapSink(Sink):
    def __init__(self, workdir: str, chunk_size: int, compression: str, jpeg_quality: int,
                 context, run_metadata: dict[str, str]):
        """context: an object whose `.control_timestep` (seconds per frame) is known by the
        time an episode arrives (the evaluation hooks); run_metadata: str -> str."""
        self.dir = os.path.join(workdir, "mcap")
        os.makedirs(self.dir, exist_ok=True)
        self.chunk_size, self.compression = chunk_size, compression
        self.jpeg_quality = jpeg_quality
        self.context = context
        self.run_metadata = run_metadata
        existing = episode_files(self.dir)
        self.last = os.path.basename(existing[-1]) if existing else None

    def episode(self, clock: Clock, record: EpisodeRecord) -> None:
        from mcap.writer import CompressionType, Writer

        from ira.sinks.rerun_sink import encode_jpeg

        dt = self.context.control_timestep
        if dt is None:
            raise RuntimeError("McapSink got an episode before the evaluation hooks knew the "
                               "control timestep")
        name = file_name(clock.step, record.index)
        T, fps = record.length, record.frames_per_step
        ns = [round(t * fps * dt * 1e9) for t in range(T)]
        with open(os.path.join(self.dir, name), "wb") as f:
            w = Writer(f, chunk_size=self.chunk_size,
                       compression=CompressionType[self.compression.upper()])
            w.start(profile=PROFILE)
            w.add_metadata("run", self.run_metadata)
            w.add_metadata("episode", {
                "step": str(clock.step), "frame": str(clock.frame), "update": str(clock.update),
                "index": str(record.index), "length": str(T),
                "return": repr(record.total_return), "frames_per_step": str(fps),
                "control_timestep": repr(dt), "frames": str(len(record.images))})
            channels = {}
            for topic, (schema_name, schema) in SCHEMAS.items():
                if topic == "/neighbours" and record.neighbours is None:
                    continue
                if topic == "/camera" and not record.images:
                    continue
                sid = w.register_schema(schema_name, "jsonschema", schema)
                channels[topic] = w.register_channel(topic, "json", sid)

            def put(topic: str, t: int, time_ns: int, message: dict) -> None:
                w.add_message(channels[topic], log_time=time_ns, publish_time=time_ns,
                              sequence=t, data=json.dumps(message).encode())

            opt = sub = None
            if record.neighbour_q is not None:
                opt, sub = opt_sub(record.neighbour_q)
            images = dict(record.images)
            for t in range(T):
                if t in images:
                    sec, nsec = divmod(ns[t], 1_000_000_000)
                    put("/camera", t, ns[t], {
                        "timestamp": {"sec": sec, "nsec": nsec}, "frame_id": "camera",
                        "data": base64.b64encode(encode_jpeg(images[t], self.jpeg_quality))
                        .decode(), "format": "jpeg"})
                put("/obs", t, ns[t], {"t": t, "obs": _floats(record.obs[t])})
                put("/action", t, ns[t], {"t": t, "action": _floats(record.action[t])})
                put("/reward", t, ns[t], {"t": t, "reward": float(record.reward[t]),
                                          "discount": float(record.discount[t]),
                                          "mc_return": float(record.mc_return[t])})
                q = record.q[t]
                msg = {"t": t, "q": _floats(q), "min_q": float(q.min())}
                msg.update({f"q{e + 1}": float(v) for e, v in enumerate(q)})
                put("/q", t, ns[t], msg)
                if record.neighbours is not None:
                    msg = {"t": t, "actions": _floats(record.neighbours[t]),
                           "distances": _floats(record.distances[t])}
                    if opt is not None:
                        msg.update(target_q=_floats(record.neighbour_q[t]), opt=int(opt[t]),
                                   sub=int(sub[t]))
                    put("/neighbours", t, ns[t], msg)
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


# ---------------------------------------------------------------------- reading


class NotMcapError(ValueError):
    """A path that is missing, empty, or not an MCAP file."""


@dataclasses.dataclass
class EpisodeFile:
    """What `read_file` recovered from one episode file.

    messages: topic -> list of (log_time ns, sequence = step t, decoded JSON dict), in file
    order; schemas: topic -> schema name; truncated: None for a complete file, else why
    reading stopped; chunks: complete chunks read.
    """

    path: str
    run: dict[str, str]
    episode: dict[str, str]
    messages: dict[str, list[tuple[int, int, dict]]]
    schemas: dict[str, str]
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
                   if t in self.schemas or t != "/neighbours")

    @property
    def expected_length(self) -> int | None:
        return int(self.episode["length"]) if "length" in self.episode else None

    @property
    def total_return(self) -> float:
        return float(sum(m["reward"] for _, _, m in self.messages.get("/reward", [])))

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
        expected = [t for t in STEP_TOPICS if t in self.schemas] or list(STEP_TOPICS[:4])
        missing = [f"{topic} {n - got.get(topic, 0)} of {n}" for topic in expected
                   if got.get(topic, 0) < n]
        frames = int(self.episode.get("frames", 0))
        if got.get("/camera", 0) < frames:
            missing.append(f"/camera {frames - got.get('/camera', 0)} of {frames}")
        return "messages lost: " + (", ".join(missing) if missing else "none") + \
            "; and the file's summary/index"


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
    channels: dict[int, str] = {}
    schema_names: dict[int, str] = {}
    def records_of(stream):  # top-level records, with each chunk's records after it
        for rec in stream:
            yield rec
            if isinstance(rec, records.Chunk):
                yield from breakup_chunk(rec, validate_crc=True)

    with open(path, "rb") as f:
        try:
            for rec in records_of(StreamReader(f, emit_chunks=True, validate_crcs=True).records):
                if isinstance(rec, records.Schema):
                    schema_names[rec.id] = rec.name
                elif isinstance(rec, records.Channel):
                    channels[rec.id] = rec.topic
                    out.schemas[rec.topic] = schema_names.get(rec.schema_id, "")
                    out.messages.setdefault(rec.topic, [])
                elif isinstance(rec, records.Message):
                    out.messages[channels[rec.channel_id]].append(
                        (rec.log_time, rec.sequence, json.loads(rec.data)))
                elif isinstance(rec, records.Metadata):
                    if rec.name in ("run", "episode"):
                        setattr(out, rec.name, dict(rec.metadata))
                elif isinstance(rec, records.Chunk):
                    out.chunks += 1
                elif isinstance(rec, records.DataEnd):
                    break  # the summary section only repeats what was read
        except (exceptions.McapError, EOFError, ValueError, struct.error) as e:
            out.truncated = (f"cut short after {size} bytes "
                             f"({type(e).__name__}{': ' + str(e) if str(e) else ''})")
    return out


def to_record(ep: EpisodeFile) -> tuple[Clock, EpisodeRecord]:
    """Rebuilds the (clock, EpisodeRecord) an episode file was written from (the complete
    steps only; images decoded to [H, W, 3] uint8). No 3D poses: MCAP does not carry them."""
    import io

    from PIL import Image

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
    for _, t, m in ep.messages.get("/camera", []):
        if t < n:
            image = Image.open(io.BytesIO(base64.b64decode(m["data"])))
            rec.images.append((t, np.asarray(image.convert("RGB"))))
    clock = Clock(int(ep.episode.get("step", 0)), int(ep.episode.get("frame", 0)),
                  int(ep.episode.get("update", 0)))
    return clock, rec
