"""How much of a run's recording is its default layout (blueprint): per segment file.

  python tools/rrd_sizes.py RUN              # RUN/recording-*.rrd
  python tools/rrd_sizes.py a.rrd b.rrd

For each file: its size, its chunks, its blueprint's chunks and the blueprint's bytes
(the file's blueprint store written alone with rerun-sdk's own writer,
`RrdReader.stream(store=...).write_rrd`, minus an empty file's header), then the totals
and the blueprints' share. Issue 43 item 8 (a blueprint per segment file).
"""

from __future__ import annotations

import glob
import os
import sys
import tempfile


def _written(stream, path: str) -> int:
    stream.write_rrd(path, application_id="sizes", recording_id="sizes")
    return os.path.getsize(path)


def sizes(path: str, scratch: str) -> dict:
    from rerun.chunk import LazyChunkStream, RrdReader

    reader = RrdReader(path)
    blueprints = reader.blueprints()
    chunks = sum(1 for _ in reader.stream().to_chunks())
    bp_chunks = bp_bytes = 0
    empty = _written(LazyChunkStream.from_iter([]), os.path.join(scratch, "empty.rrd"))
    for i, store in enumerate(blueprints):
        bp_chunks += sum(1 for _ in reader.stream(store=store).to_chunks())
        bp_bytes += _written(reader.stream(store=store),
                             os.path.join(scratch, f"bp{i}.rrd")) - empty
    return {"file": path, "bytes": os.path.getsize(path), "chunks": chunks,
            "blueprints": len(blueprints), "blueprint_chunks": bp_chunks,
            "blueprint_bytes": bp_bytes}


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__.strip())
        return 2
    files = []
    for a in argv:
        files += sorted(glob.glob(os.path.join(a, "recording-*.rrd"))) if os.path.isdir(a) \
            else [a]
    total = bp = 0
    with tempfile.TemporaryDirectory() as scratch:
        for f in files:
            s = sizes(f, scratch)
            total += s["bytes"]
            bp += s["blueprint_bytes"]
            print(f"{os.path.basename(f)}: {s['bytes']} B, {s['chunks']} data chunks, "
                  f"{s['blueprints']} blueprint(s): {s['blueprint_chunks']} chunks, "
                  f"{s['blueprint_bytes']} B")
    print(f"total: {len(files)} file(s), {total} B, blueprints {bp} B "
          f"({100 * bp / max(total, 1):.1f} %)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
