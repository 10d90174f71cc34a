r"""Inspects the MCAP evaluation recordings of a run (`<workdir>/mcap/eval-<step>-<i>.mcap`).

  python tools/replay_mcap.py list runs/cheetah-run/ira/seed0          # every episode
  python tools/replay_mcap.py show RUN --episode=50000 --start=0 --end=20   # per-step table
  python tools/replay_mcap.py export RUN --episode=50000 --out=clip.gif     # or clip.mp4
  python tools/replay_mcap.py rerun RUN --episode=50000 --out=ep.rrd        # for the viewer
  python tools/replay_mcap.py values RUN [--jsonl values.jsonl]   # predicted Q vs MC return

PATH is a run directory, its mcap/ directory, or one .mcap file. --episode picks a file of
a directory by evaluation step (STEP or STEP:INDEX; default: the last one). A file cut
short by a killed run is read up to its last complete chunk, and the tool says what was
lost; one cut before the channels a command needs is a one-line error naming them. A
missing, empty or non-MCAP file is a one-line error with exit status 2. Reads the protobuf
files written now and the JSON files written before.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402

from ira.evaluation import discounted_returns, value_gap  # noqa: E402
from ira.sinks import mcap_sink  # noqa: E402
from ira.sinks.mcap_sink import EpisodeFile, NotMcapError  # noqa: E402


class ToolError(Exception):
    """Bad input: printed as one line, exit status 2."""


def files_of(path: str) -> list[str]:
    """The episode files that PATH names (a file, a run directory or its mcap/ directory)."""
    if not os.path.exists(path):
        raise ToolError(f"{path}: no such file or directory")
    if os.path.isfile(path):
        return [path]
    directory = os.path.join(path, "mcap") if os.path.isdir(os.path.join(path, "mcap")) \
        else path
    found = mcap_sink.episode_files(directory)
    if not found:
        raise ToolError(f"{path}: no eval-<step>-<index>.mcap files in {directory}")
    return found


def pick(path: str, episode: str | None) -> str:
    found = files_of(path)
    if episode is None or len(found) == 1 and os.path.isfile(path):
        return found[-1]
    step, _, index = episode.partition(":")
    try:
        name = mcap_sink.file_name(int(step), int(index or 0))
    except ValueError:
        raise ToolError(f"--episode={episode!r}: expected STEP or STEP:INDEX, e.g. "
                        "--episode=50000") from None
    for f in found:
        if os.path.basename(f) == name:
            return f
    steps = ", ".join(os.path.basename(f)[5:-5] for f in found[-8:])
    raise ToolError(f"no episode {episode} under {path} (the last ones: {steps})")


def read(path: str) -> EpisodeFile:
    ep = mcap_sink.read_file(path)
    if ep.truncated:
        print(f"warning: {path} was {ep.truncated}: recovered {ep.length} of "
              f"{ep.expected_length if ep.expected_length is not None else '?'} steps in "
              f"{ep.chunks} complete chunk(s); {ep.lost()}", file=sys.stderr)
    return ep


# ---------------------------------------------------------------------- commands


def cmd_list(args) -> None:
    files = files_of(args.path)
    first = True
    for path in files:
        ep = read(path)
        if first and ep.run:
            cfg = ep.run.get("config", "")
            print(f"run: {ep.run.get('workdir', '?')}  seed {ep.run.get('seed', '?')}  commit "
                  f"{ep.run.get('commit', '?')}  ({len(cfg)} bytes of config)")
            print(f"{'file':<26} {'step':>9} {'i':>2} {'return':>9} {'length':>6} "
                  f"{'frames':>6} {'time range (s)':>16}  channels")
            first = False
        tr = ep.time_range()
        times = f"{tr[0] / 1e9:7.3f}-{tr[1] / 1e9:7.3f}" if tr else "-"
        chans = ", ".join(f"{t} {len(m)}" for t, m in ep.messages.items())
        expected = ep.expected_length if ep.expected_length is not None else "?"
        length = str(ep.length) + ("" if not ep.truncated else f"/{expected}")
        print(f"{os.path.basename(path):<26} {ep.episode.get('step', '?'):>9} "
              f"{ep.episode.get('index', '?'):>2} {ep.total_return:9.2f} {length:>6} "
              f"{len(ep.messages.get('/camera', [])):>6} {times:>16}  {chans}"
              + ("  [TRUNCATED]" if ep.truncated else ""))


def _vec(values, width: int = 4) -> str:
    v = np.asarray(values, np.float64)
    shown = " ".join(f"{x:+.2f}" for x in v[:width])
    return f"[{shown}{' ...' if len(v) > width else ''}]"


def cmd_show(args) -> None:
    path = pick(args.path, args.episode)
    ep = read(path)
    ep.require()
    by_topic = {t: {seq: m for _, seq, m in msgs} for t, msgs in ep.messages.items()}
    n = ep.complete_steps
    end = n if args.end is None else min(args.end, n)
    print(f"{os.path.basename(path)}: step {ep.episode.get('step')}, episode "
          f"{ep.episode.get('index')}, {ep.length} steps, return {ep.total_return:.2f}")
    print(f"{'t':>4} {'|obs|':>7} {'obs':<30} {'action':<30} {'reward':>7} {'min_q':>8} "
          f"{'q':<18} neighbours")
    for t in range(args.start, end):
        obs = np.asarray(by_topic["/obs"][t]["obs"])
        action = by_topic["/action"][t]["action"]
        r = by_topic["/reward"][t]
        q = by_topic["/q"][t]
        nb = by_topic.get("/neighbours", {}).get(t)
        text = "-"
        if nb is not None:
            text = f"k={len(nb['distances'])} d0={nb['distances'][0]:.3f}"
            if "opt" in nb:
                o, s = nb["opt"], nb["sub"]
                text += (f" opt={o} (d={nb['distances'][o]:.3f}, Q'={nb['target_q'][o]:.2f})"
                         f" sub={s} (Q'={nb['target_q'][s]:.2f})")
        print(f"{t:>4} {np.linalg.norm(obs):7.3f} {_vec(obs):<30} {_vec(action):<30} "
              f"{r['reward']:7.3f} {mcap_sink.predicted_q(q):8.3f} {_vec(q['q'], 2):<18} {text}")


def frames_of(ep: EpisodeFile) -> tuple[list[np.ndarray], float]:
    """Decoded camera frames [H, W, 3] uint8 and their rate (frames per simulated second)."""
    _, record, _ = mcap_sink.to_record(ep)
    if not record.images:
        raise ToolError(f"{ep.path} has no camera frames (rendering was off or not due at "
                        "that evaluation: see logging.render.every_evals)")
    times = [t for t, _, _ in ep.messages["/camera"]]
    fps = 1e9 / float(np.median(np.diff(times))) if len(times) > 1 else 10.0
    return [img for _, img in record.images], fps


def cmd_export(args) -> None:
    path = pick(args.path, args.episode)
    frames, fps = frames_of(read(path))
    fps = args.fps or fps
    ext = os.path.splitext(args.out)[1].lower()
    if ext not in (".gif", ".mp4"):
        raise ToolError(f"--out={args.out}: give a .gif or .mp4 file name")
    from ira.sinks import video

    (video.write_gif if ext == ".gif" else video.write_mp4)(args.out, frames, fps)
    print(f"wrote {len(frames)} frames at {fps:.1f} fps to {args.out}")


def cmd_rerun(args) -> None:
    from ira.sinks.rerun_sink import Layout, RerunSink

    path = pick(args.path, args.episode)
    out_dir = os.path.dirname(os.path.abspath(args.out))
    if not os.path.isdir(out_dir):
        raise ToolError(f"--out={args.out}: no directory {out_dir}: create it or pick another")
    ep = read(path)
    clock, record, scene = mcap_sink.to_record(ep)
    sink = RerunSink(os.path.dirname(os.path.abspath(args.out)), "ira_replay", 90, Layout(),
                     scene_source=scene, properties={"source": os.path.abspath(path)},
                     single_file=args.out)
    sink.episode(clock, record)
    sink.close()
    print(f"wrote {record.length} steps, {len(record.images)} frames"
          f"{' and the 3D scene' if scene else ' (no 3D scene in this file)'} of "
          f"{os.path.basename(path)} to {args.out} (open with: rerun {args.out})")


def _gamma(ep: EpisodeFile, given: float | None, path: str) -> float:
    if given is not None:
        return given
    try:
        return float(json.loads(ep.run["config"])["agent"]["discount"])
    except (KeyError, TypeError, ValueError):
        raise ToolError(f"{path} does not name its discount: pass --gamma") from None


def cmd_values(args) -> None:
    """Predicted Q (min over critics; one critic's Q or V) vs the discounted MC return
    (recomputed from the rewards at the run's discount, or --gamma), averaged over the
    steps whose MC return is nearly complete (ira.evaluation.complete_steps), per episode."""
    rows, lines = [], []  # printed after every file was read: an error prints no table
    for path in files_of(args.path):
        ep = read(path)
        ep.require(("/reward", "/q"))
        n = ep.complete_steps
        reward = [m for _, _, m in ep.messages["/reward"]][:n]
        min_q = np.array([mcap_sink.predicted_q(m) for _, _, m in ep.messages["/q"]][:n])
        discount = np.array([m["discount"] for m in reward])
        gamma = _gamma(ep, args.gamma, path)
        mc = discounted_returns(np.array([m["reward"] for m in reward]), discount, gamma)
        gap = value_gap(min_q, mc, discount, gamma)
        meta = {k: int(ep.episode[k]) for k in ("step", "index", "frame") if k in ep.episode}
        row = {**meta, "return": ep.total_return,
               **({f"head_{k}": v for k, v in gap.items()} if gap else {})}
        rows.append(row)
        if gap:
            cells = (f"{gap['steps']:5.0f} {gap['q']:9.2f} {gap['mc_return']:9.2f} "
                     f"{gap['gap']:+9.2f}")
        else:  # say why no step counts
            of = f" of {ep.expected_length}" if ep.truncated and ep.expected_length else ""
            why = f"{n}{of} steps readable"
            if n and 0 < gamma < 1:
                tail = math.ceil(math.log(0.05) / math.log(gamma))
                why += (f"; at gamma {gamma:g} a step's MC return is nearly complete only "
                        f"{tail} steps before the end")
            cells = f"{0:5d} {'-':>9} {'-':>9} {'-':>9}  ({why})"
        lines.append(f"{os.path.basename(path):<26} {row.get('step', '?'):>9} "
                     f"{row.get('index', '?'):>2} {ep.total_return:9.2f} {cells}")
    print(f"{'file':<26} {'step':>9} {'i':>2} {'return':>9} {'steps':>5} {'Q':>9} {'MC':>9} "
          f"{'Q - MC':>9}")
    for line in lines:
        print(line)
    if args.jsonl:
        tmp = args.jsonl + ".tmp"
        with open(tmp, "w") as f:
            f.writelines(json.dumps(r) + "\n" for r in rows)
        os.replace(tmp, args.jsonl)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0].strip(),
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    sub = p.add_subparsers(dest="command", required=True)

    def add(name: str, help_: str, fn):
        s = sub.add_parser(name, help=help_, description=help_)
        s.add_argument("path", help="run directory, its mcap/ directory, or one .mcap file")
        s.set_defaults(fn=fn)
        if name not in ("list", "values"):
            s.add_argument("--episode", help="STEP or STEP:INDEX (default: the last episode)")
        return s

    add("list", "list the episodes: return, length, frames, channels, time range", cmd_list)
    s = add("show", "print a per-step table of one episode", cmd_show)
    s.add_argument("--start", type=int, default=0, help="first step (default 0)")
    s.add_argument("--end", type=int, default=None, help="one past the last step")
    s = add("export", "write an episode's camera frames to a GIF or MP4", cmd_export)
    s.add_argument("--out", required=True, help="output file, .gif or .mp4")
    s.add_argument("--fps", type=float, default=None,
                   help="frame rate (default: real time, from the frames' sim timestamps)")
    s = add("rerun", "re-log one episode into an .rrd for the Rerun viewer", cmd_rerun)
    s.add_argument("--out", required=True, help="output .rrd file")
    s = add("values", "predicted Q vs discounted MC return per episode, over the steps whose "
            "MC return is nearly complete (tail weight gamma^(T-t) <= 0.05)", cmd_values)
    s.add_argument("--gamma", type=float, default=None,
                   help="discount (default: the run's agent.discount, from the file)")
    s.add_argument("--jsonl", default=None, help="also write the rows to this JSONL file")
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        args.fn(args)
    except (ToolError, NotMcapError) as e:  # IncompleteEpisodeError included
        print(f"error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # e.g. piped into `head`
        return 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
