r"""Looks at a run's recordings the way a user does, tab by tab, and measures the 3D view.

  python tools/screenshot_recording.py RUN --out=shots/            # a run's recording-*.rrd
  python tools/screenshot_recording.py ep.mcap --out=shots/        # an MCAP episode in Rerun
  python tools/screenshot_recording.py RUN --min_share=0.003 --size=1600x1000

It serves the files as a user opens them (`rerun --serve-web FILES`, the rerun-sdk's CLI:
nothing added, no blueprint sent), opens Rerun's web viewer in headless Chromium (Debian's
`chromium`; WebGL through SwiftShader, so no GPU is needed) over the DevTools protocol, waits
until the picture stops changing and writes `<out>/<tab>.png` for the tab the recording
opens on (a run's: Training); then it clicks the next tab's title in the viewer's tab bar,
as a user does, waits again and writes that tab's PNG, in the tabs' order (Training,
Evaluation, Probes, Log). The page is loaded once.

For each shot it measures the 3D panel (`panel_share`): the region of the scene's
background colour, and the share of its pixels that are neither that background nor the
grid drawn over it (a colour on the line from the background to the grid's colour), i.e.
the share that differs from an empty grid. It prints one line per tab; a run's Evaluation
tab whose share is below `--min_share` (or that has no 3D panel) makes the exit status 1.
The default, 0.003, lies between what a recording from before issue 43's framing change
gives (walker-walk at commit 9dc1df1: the automatic eye frames the 500 m floor, the body is
a few pixels wide, 0.0003 of the panel) and today's (0.012 on cheetah-run and Gymnasium's
HalfCheetah, the thinnest bodies; every task in docs/recordings/tasks/README.md).

Needs: `apt-get install chromium` (the tool says so if it is missing). Slow on a 2-core CPU
machine (the viewer is software-rendered): see docs/recordings/tasks/README.md for measured
times. A picture counts as settled after `--still` identical screenshots 3 s apart; on a
machine loaded enough to stall the viewer's streaming for longer, a shot can still come out
half loaded (look at it). Not part of the tests (`tests/test_screenshot_share.py` checks
`panel_share` and `tab_titles` on synthetic pictures).
"""

from __future__ import annotations

import argparse
import base64
import dataclasses
import glob
import io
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

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# The Evaluation tab's 3D view (ira/sinks/rerun_sink.py, `blueprint`): its background and its
# grid's colour (drawn with alpha, so on screen a blend of the two).
SCENE_BACKGROUND = (205, 210, 218)
GRID_COLOR = (90, 90, 90)
COLOR_TOL = 12.0  # RGB distance still counted as background / grid (antialiasing, dithering)
MIN_SHARE = 0.003
DEFAULT_TABS = ("Training", "Evaluation", "Probes", "Log")
TAB_BAR_BOTTOM = 70  # px: the viewer's top bar and tab bar end above this row (1600x1000)
CLICK_TRIES = 4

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

    def click(self, x: float, y: float, pause: float = 1.5) -> None:
        """Moves to (x, y), then presses and releases the left button, `pause` s apart (the
        viewer must have drawn a frame with the pointer over the title: on a loaded machine
        a frame takes seconds, and a click sent at once is lost)."""
        for kind in ("mouseMoved", "mousePressed", "mouseReleased"):
            extra = {} if kind == "mouseMoved" else {"button": "left", "clickCount": 1}
            self.call("Input.dispatchMouseEvent", type=kind, x=x, y=y, **extra)
            time.sleep(pause)


def decode(png: bytes) -> np.ndarray:
    """PNG bytes -> [H, W, 3] uint8."""
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


@dataclasses.dataclass(frozen=True)
class Share:
    """The 3D panel of a shot: its box (x0, y0, x1, y1) and the share of its pixels that
    differ from an empty grid; box None where no panel was found."""

    box: tuple[int, int, int, int] | None
    share: float

    def __str__(self) -> str:
        if self.box is None:
            return "no 3D panel"
        x0, y0, x1, y1 = self.box
        return f"3D panel {x1 - x0}x{y1 - y0} px at ({x0}, {y0}): {self.share:.4f} non-grid"


def grid_like(rgb: np.ndarray, background=SCENE_BACKGROUND, grid=GRID_COLOR,
              tol: float = COLOR_TOL) -> np.ndarray:
    """[..., 3] -> bool: whether each pixel is the background, the grid, or a blend of the two
    (within `tol` of the segment between them in RGB)."""
    p = rgb.astype(np.float32) - np.asarray(background, np.float32)
    d = np.asarray(grid, np.float32) - np.asarray(background, np.float32)
    t = np.clip((p @ d) / float(d @ d), 0.0, 1.0)
    return np.linalg.norm(p - t[..., None] * d, axis=-1) <= tol


def panel_share(rgb: np.ndarray, background=SCENE_BACKGROUND, grid=GRID_COLOR,
                tol: float = COLOR_TOL, min_px: int = 40) -> Share:
    """The 3D panel in a screenshot and the share of it that is not an empty grid.

    The panel is the box of the rows and columns that hold at least `min_px` pixels of the
    scene's background colour (so the UI around it, text, the camera image do not count);
    inside it every pixel that is not `grid_like` counts as drawn (the body, its shadow-free
    shading, anything else the scene shows)."""
    bg = np.linalg.norm(rgb.astype(np.float32) - np.asarray(background, np.float32),
                        axis=-1) <= 3.0
    rows = np.nonzero(bg.sum(1) >= min_px)[0]
    cols = np.nonzero(bg.sum(0) >= min_px)[0]
    if len(rows) == 0 or len(cols) == 0:
        return Share(None, 0.0)
    y0, y1, x0, x1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    inside = rgb[y0:y1, x0:x1]
    drawn = ~grid_like(inside, background, grid, tol)
    return Share((x0, y0, x1, y1), float(drawn.mean()))


def tab_titles(rgb: np.ndarray, gap: int = 10, ink: int = 600) -> list[tuple[int, int]]:
    """(x, y) centres of the titles in the viewport's tab bar (left to right).

    Rerun's web viewer (0.41, light theme) draws the left panel with a one-pixel border
    column of a constant grey (the first such column from the left); the tab bar is the
    first band of dark ("ink": R + G + B below `ink`) rows right of it, below the top bar;
    its titles (icon and name) are the runs of ink columns that lie more than `gap` pixels apart."""
    h, w, _ = rgb.shape
    a = rgb.astype(np.int32)
    lo, hi = 35, int(h * 0.6)
    col = a[lo:hi]
    border = None
    for x in range(40, w // 2):
        c = col[:, x]
        if (c == c[0]).all() and c[0].sum() < 3 * 245:
            border = x
            break
    if border is None:
        return []
    top = a[28:120, border + 3:]
    dark = (top.sum(2) < ink)
    rows = np.nonzero(dark.any(1))[0]
    if len(rows) == 0:
        return []
    band_end = rows[0]
    while band_end + 1 < len(dark) and dark[band_end + 1].any():
        band_end += 1
    y0, y1 = rows[0], band_end + 1
    xs = np.nonzero(dark[y0:y1].any(0))[0]
    runs, start, prev = [], xs[0], xs[0]
    for x in xs[1:]:
        if x - prev > gap:
            runs.append((start, prev))
            start = x
        prev = x
    runs.append((start, prev))
    yc = 28 + (y0 + y1) // 2
    return [(int(border + 3 + (s + e) // 2), int(yc)) for s, e in runs]


def settled(browser: Browser, min_wait: float, timeout: float, still: int) -> bytes:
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


def tab_names(files: list[str]) -> list[str] | None:
    """The run's tabs in order, from its config.json and this checkout's layout (the default
    four where that fails: a run from an older commit); None for a file that is not a run's."""
    config = os.path.join(os.path.dirname(os.path.abspath(files[0])), "config.json")
    if not os.path.exists(config):
        return None
    try:
        import rerun.blueprint as rrb

        from ira.sinks import rerun_sink

        with open(config) as f:
            config = json.load(f)
        layout = rerun_sink.Layout.of(config, int(config["logging"]["probes"]["num"]))
        root = rerun_sink.blueprint(layout).root_container
        if isinstance(root, rrb.Tabs):
            return [c.name for c in root.contents]
    except Exception as e:  # noqa: BLE001 - an older run's config: say so, use the default
        print(f"note: tabs from the default layout ({type(e).__name__}: {e})", file=sys.stderr)
    return list(DEFAULT_TABS)


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0].strip(),
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("path", help="a run directory (its recording-*.rrd), one .rrd, or one .mcap")
    p.add_argument("--out", required=True, help="directory for the PNGs")
    p.add_argument("--tabs", default=None,
                   help="comma-separated tab names to write (default: all); the tool still "
                        "clicks through the tabs before them, in order")
    p.add_argument("--size", default="1600x1000", help="viewport WIDTHxHEIGHT in pixels")
    p.add_argument("--min_share", type=float, default=MIN_SHARE,
                   help="the least share of the Evaluation tab's 3D panel that must differ "
                        "from an empty grid (exit status 1 below it)")
    p.add_argument("--min_wait", type=float, default=30.0,
                   help="seconds to wait after opening before the picture may count as settled")
    p.add_argument("--tab_wait", type=float, default=10.0,
                   help="seconds to wait after a click before the picture may count as settled")
    p.add_argument("--still", type=int, default=6,
                   help="identical screenshots in a row (3 s apart) that count as settled")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds per tab at most")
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
    browser = server = None
    failed = []
    try:
        is_mcap = args.path.endswith(".mcap")
        if is_mcap and not os.path.isfile(args.path):
            raise ToolError(f"{args.path}: no such file")
        files = [args.path] if is_mcap else recordings(args.path)
        names = None if is_mcap else tab_names(files)
        wanted = args.tabs.split(",") if args.tabs else names
        if names is not None and wanted:
            unknown = [t for t in wanted if t not in names]
            if unknown:
                raise ToolError(f"no tab {', '.join(unknown)} (tabs: {', '.join(names)})")
            names = names[:max(names.index(t) for t in wanted) + 1]
        os.makedirs(args.out, exist_ok=True)
        t_start = time.time()
        web, grpc = free_port(), free_port()
        server = subprocess.Popen(
            [rerun_cli, "--serve-web", "--bind=127.0.0.1", f"--web-viewer-port={web}",
             f"--port={grpc}", "--renderer=webgl", *files],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            env={**os.environ, "CI": "true"}, start_new_session=True)
        wait_for(f"http://127.0.0.1:{web}/", 60)
        browser = Browser(width, height)
        print(f"chromium WebGL: {browser.webgl()}", file=sys.stderr)
        proxy = f"rerun%2Bhttp://127.0.0.1:{grpc}/proxy"
        browser.goto(f"http://127.0.0.1:{web}/?url={proxy}&renderer=webgl")
        shots = ["mcap" if is_mcap else "viewer"] if names is None else names
        for i, name in enumerate(shots):
            t0 = time.time()
            if i == 0:
                png = settled(browser, args.min_wait, args.timeout, args.still)
                # Where the titles are, before any is selected (a selected one is drawn on a
                # blue button that runs into its neighbours); they stay put when tabs change.
                titles = tab_titles(decode(png))
                if names is not None and len(titles) < len(names):
                    raise ToolError(f"found {len(titles)} tab titles in the tab bar, expected "
                                    f"{len(names)} ({', '.join(names)}) in the shot of {name}")
            else:
                below = decode(png)[TAB_BAR_BOTTOM:]
                for attempt in range(CLICK_TRIES):  # until the picture under the tab bar changes
                    browser.click(*titles[i], pause=1.5 * (attempt + 1))
                    time.sleep(3.0 * (attempt + 1))
                    if not np.array_equal(decode(browser.screenshot())[TAB_BAR_BOTTOM:], below):
                        break
                else:
                    stuck = os.path.join(args.out, f"{name.lower()}-not-reached.png")
                    with open(stuck, "wb") as f:
                        f.write(browser.screenshot())
                    raise ToolError(f"clicking {name}'s title at {titles[i]} changed nothing "
                                    f"({CLICK_TRIES} tries; the page as it stayed: {stuck})")
                png = settled(browser, args.tab_wait, args.timeout, args.still)
            share = panel_share(decode(png))
            verdict = ""
            if name == "Evaluation":
                ok = share.box is not None and share.share >= args.min_share
                verdict = f" (>= {args.min_share}: ok)" if ok else \
                    f" (below --min_share={args.min_share}: FAIL)"
                if not ok:
                    failed.append(name)
            out = os.path.join(args.out, f"{name.lower()}.png")
            if wanted is None or name in wanted:
                with open(out, "wb") as f:
                    f.write(png)
            else:
                out = f"({name}, not written)"
            print(f"{out}: {name}: {share}{verdict}; {time.time() - t0:.0f} s", flush=True)
        print(f"total {time.time() - t_start:.0f} s for {len(shots)} tab(s)")
    except ToolError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: the viewer server and chromium are stopped", file=sys.stderr)
        return 130
    finally:
        if browser is not None:
            browser.close()
        if server is not None:
            os.killpg(server.pid, signal.SIGTERM)
            server.wait(timeout=20)
    if failed:
        print(f"FAIL: {', '.join(failed)}: the 3D panel is (nearly) an empty grid",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
