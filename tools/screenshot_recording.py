r"""Looks at a run's recordings the way a user does: one PNG per tab of Rerun's web viewer.

  python tools/screenshot_recording.py RUN --out=shots/            # a run's recording-*.rrd
  python tools/screenshot_recording.py ep.mcap --out=shots/        # an MCAP episode in Rerun
  python tools/screenshot_recording.py RUN --tabs=Training,Evaluation --size=1600x1000

It serves the files with Rerun's own web viewer (`rerun --serve-web`, the rerun-sdk's CLI),
opens the viewer in headless Chromium (Debian's `chromium`; WebGL through SwiftShader, so no
GPU is needed) over the DevTools protocol, and writes `<out>/<tab>.png` once the picture has
stopped changing. The viewer shows a recording through its default blueprint; the tool
switches tabs by serving, with the recording, a copy of that blueprint with another tab
active (built by `ira.sinks.rerun_sink.blueprint` of the checkout it runs from, so run it
from the commit that wrote the recording), and sends it once more, as the active one, after
the recording has loaded (a run re-sends its own after the first 3D poses, which would
win). Nothing else of the layout is changed.

Needs: `apt-get install chromium` (the tool says so if it is missing). Slow on a 2-core CPU
machine (the viewer is software-rendered and each tab is a fresh page load): measured
55-90 s per tab on a quiet machine (5 min for a run's four tabs), 2.5-4.5 min per tab under
heavy load. A picture counts as settled after 15 s without change; on a machine loaded
enough to stall the viewer's streaming for longer, a shot can still come out half loaded
(look at it). Not part of the tests.
"""

from __future__ import annotations

import argparse
import base64
import glob
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

CHROMIUM_FLAGS = [  # what works on a closed network without a GPU
    "--headless=new", "--no-sandbox", "--disable-gpu-sandbox", "--no-first-run",
    "--disable-quic", "--disable-background-networking", "--disable-component-update",
    "--disable-sync", "--disable-default-apps", "--disable-extensions", "--mute-audio",
    "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist", "--enable-webgl", "--hide-scrollbars",
]


class ToolError(Exception):
    """Bad input or a missing program: printed as one line, exit status 2."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(url: str, timeout: float) -> None:
    deadline = time.time() + timeout
    while True:
        try:
            with urllib.request.urlopen(url, timeout=2):
                return
        except OSError:
            if time.time() > deadline:
                raise ToolError(f"{url} did not answer within {timeout:.0f} s") from None
            time.sleep(0.3)


class Browser:
    """Headless Chromium driven over the Chrome DevTools protocol (one page)."""

    def __init__(self, width: int, height: int):
        exe = shutil.which("chromium") or shutil.which("chromium-browser")
        if exe is None:
            raise ToolError("no chromium on PATH: apt-get install -y chromium")
        self.profile = tempfile.mkdtemp(prefix="ira-chromium-")
        self.proc = subprocess.Popen(
            [exe, *CHROMIUM_FLAGS, f"--user-data-dir={self.profile}",
             f"--window-size={width},{height}", "--remote-debugging-port=0", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        port_file = os.path.join(self.profile, "DevToolsActivePort")
        deadline = time.time() + 60
        while not os.path.exists(port_file) or os.path.getsize(port_file) == 0:
            if self.proc.poll() is not None or time.time() > deadline:
                raise ToolError("chromium did not start (run it by hand with --headless to see "
                                "why)")
            time.sleep(0.2)
        port = int(open(port_file).read().split()[0])
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list") as r:
            page = next(t for t in json.load(r) if t["type"] == "page")
        from websockets.sync.client import connect

        self.ws = connect(page["webSocketDebuggerUrl"], max_size=64 * 2**20, legacy=True)
        self.next_id = 0
        self.call("Emulation.setDeviceMetricsOverride", width=width, height=height,
                  deviceScaleFactor=1, mobile=False)

    def call(self, method: str, **params):
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=120))
            if msg.get("id") == self.next_id:
                if "error" in msg:
                    raise ToolError(f"chromium: {method}: {msg['error'].get('message')}")
                return msg.get("result", {})

    def goto(self, url: str) -> None:
        self.call("Page.navigate", url=url)

    def screenshot(self) -> bytes:
        return base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])

    def webgl(self) -> str:
        expr = ("(() => { const c = document.createElement('canvas'); const g = "
                "c.getContext('webgl2'); return g ? g.getParameter(g.VERSION) : 'none'; })()")
        return self.call("Runtime.evaluate", expression=expr)["result"].get("value", "?")

    def close(self) -> None:
        try:
            self.ws.close()
        finally:
            os.killpg(self.proc.pid, signal.SIGTERM)
            self.proc.wait(timeout=20)
            shutil.rmtree(self.profile, ignore_errors=True)


def settled(browser: Browser, min_wait: float, timeout: float, still: int = 6) -> bytes:
    """A screenshot once `still` consecutive ones (3 s apart) are identical, after min_wait
    (the viewer streams the files in; on a loaded machine it may pause for a few seconds)."""
    time.sleep(min_wait)
    deadline = time.time() + timeout
    last, same = None, 0
    while True:
        shot = browser.screenshot()
        same = same + 1 if shot == last else 0
        if same >= still - 1 or time.time() > deadline:
            return shot
        last = shot
        time.sleep(3)


def recordings(path: str) -> list[str]:
    if os.path.isdir(path):
        found = sorted(glob.glob(os.path.join(path, "recording-*.rrd")))
        if not found:
            raise ToolError(f"{path}: no recording-*.rrd files")
        return found
    if not os.path.isfile(path):
        raise ToolError(f"{path}: no such file or directory")
    return [path]


def run_blueprints(files: list[str], tabs: list[str] | None, tmp: str, app_id: str
                   ) -> list[tuple[str, str, object]]:
    """(tab name, .rbl path, blueprint) per tab of the run's default blueprint, that tab
    active."""
    import rerun.blueprint as rrb

    from ira.sinks import rerun_sink

    config = os.path.join(os.path.dirname(os.path.abspath(files[0])), "config.json")
    if not os.path.exists(config):  # not a run's recording: its own blueprint, one shot
        return [("viewer", "", None)]
    with open(config) as f:
        config = json.load(f)
    layout = rerun_sink.Layout.of(config, int(config["logging"]["probes"]["num"]))
    bp = rerun_sink.blueprint(layout)
    root = bp.root_container
    if not isinstance(root, rrb.Tabs):
        return [("viewer", "", None)]
    names = [c.name for c in root.contents]
    wanted = tabs or names
    unknown = [t for t in wanted if t not in names]
    if unknown:
        raise ToolError(f"no tab {', '.join(unknown)} in the blueprint (tabs: {', '.join(names)})")
    out = []
    for name in wanted:
        tab = rerun_sink.blueprint(layout, active_tab=names.index(name))
        path = os.path.join(tmp, f"{name}.rbl")
        tab.save(app_id, path)
        out.append((name, path, tab))
    return out


def activate(blueprint, app_id: str, recording_id: str, grpc: int) -> None:
    """Sends `blueprint` to the served viewer as the active one, after the recording's own
    (a run re-sends its blueprint after the first 3D poses, which would win over the .rbl
    served beside it and leave every shot on the first tab)."""
    import rerun as rr

    rec = rr.RecordingStream(app_id, recording_id=recording_id)  # no new, empty recording
    rec.connect_grpc(f"rerun+http://127.0.0.1:{grpc}/proxy")
    rec.send_blueprint(blueprint, make_active=True, make_default=False)
    rec.flush()
    rec.disconnect()


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0].strip(),
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("path", help="a run directory (its recording-*.rrd), one .rrd, or one .mcap")
    p.add_argument("--out", required=True, help="directory for the PNGs")
    p.add_argument("--tabs", default=None, help="comma-separated tab names (default: all)")
    p.add_argument("--size", default="1600x1000", help="viewport WIDTHxHEIGHT in pixels")
    p.add_argument("--min_wait", type=float, default=30.0,
                   help="seconds to wait after opening before the picture may count as settled")
    p.add_argument("--timeout", type=float, default=240.0, help="seconds per tab at most")
    args = p.parse_args(argv)
    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        print(f"error: --size={args.size!r}: expected WIDTHxHEIGHT, e.g. 1600x1000",
              file=sys.stderr)
        return 2
    rerun_cli = os.path.join(os.path.dirname(sys.executable), "rerun")
    # SIGTERM (a timeout, a kill) unwinds like Ctrl-C, so the `finally`s below stop the
    # viewer server and Chromium (their own sessions, which a signal to us does not reach).
    signal.signal(signal.SIGTERM, _interrupt)
    browser = None
    try:
        is_mcap = args.path.endswith(".mcap")
        files = [args.path] if is_mcap else recordings(args.path)
        if is_mcap and not os.path.isfile(args.path):
            raise ToolError(f"{args.path}: no such file")
        os.makedirs(args.out, exist_ok=True)
        tmp = tempfile.mkdtemp(prefix="ira-shots-")
        app_id = recording_id = None
        if not is_mcap:
            from rerun.chunk import RrdReader

            first = RrdReader(files[0]).recordings()[0]
            app_id, recording_id = first.application_id, first.recording_id
        tabs = [("mcap", "", None)] if is_mcap else run_blueprints(
            files, args.tabs.split(",") if args.tabs else None, tmp, app_id)
        browser = Browser(width, height)
        print(f"chromium WebGL: {browser.webgl()}", file=sys.stderr)
        for name, rbl, tab in tabs:
            t0 = time.time()
            web, grpc = free_port(), free_port()
            server = subprocess.Popen(
                [rerun_cli, "--serve-web", "--bind=127.0.0.1", f"--web-viewer-port={web}",
                 f"--port={grpc}", "--renderer=webgl", *files, *([rbl] if rbl else [])],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                env={**os.environ, "CI": "true"}, start_new_session=True)
            try:
                wait_for(f"http://127.0.0.1:{web}/", 60)
                proxy = f"rerun%2Bhttp://127.0.0.1:{grpc}/proxy"
                browser.goto(f"http://127.0.0.1:{web}/?url={proxy}&renderer=webgl")
                png = settled(browser, args.min_wait, args.timeout)
                if tab is not None:
                    activate(tab, app_id, recording_id, grpc)
                    png = settled(browser, 5.0, args.timeout)
            finally:
                os.killpg(server.pid, signal.SIGTERM)
                server.wait(timeout=20)
            out = os.path.join(args.out, f"{name.lower()}.png")
            with open(out, "wb") as f:
                f.write(png)
            print(f"{out}: {len(png) // 1024} KB in {time.time() - t0:.0f} s")
        shutil.rmtree(tmp, ignore_errors=True)
    except ToolError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: the viewer server and chromium are stopped", file=sys.stderr)
        return 130
    finally:
        if browser is not None:
            browser.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
