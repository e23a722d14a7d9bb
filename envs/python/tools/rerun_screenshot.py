"""A screenshot of a recording as a person sees it: the pinned rerun's web viewer
(`rerun --serve-web`, rerun-sdk of the Rust crate's version) in headless Chromium, WebGL on
SwiftShader (rerun's WebGPU path panics in software), driven over the DevTools protocol.

    .venv/viewer/bin/python envs/python/tools/rerun_screenshot.py RRD OUT.png \
        [--width 1600] [--height 1000] [--wait 600] [--settle 30] [--chromium chromium]

scripts/rerun-screenshot.sh is the documented front end. The viewer opens the recording with
the layout it carries (its blueprint) and, when the time panel follows the data, at the last
step. The viewer loads the data a little per frame and SwiftShader draws slowly, so the page is
captured every 5 s until the picture has not changed for `--settle` seconds (30: a loaded
software-rendered frame can take several seconds); `--wait` bounds the whole (seconds). Prints one JSON line: the file, its size
and how many distinct colours it has.
"""

import argparse
import base64
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request

import websockets.sync.client


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_http(url, seconds):
    """The body of `url` once it answers, within `seconds`."""
    deadline = time.monotonic() + seconds
    while True:
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                return r.read()
        except OSError:
            if time.monotonic() > deadline:
                raise SystemExit(f"rerun_screenshot: nothing answered at {url} within {seconds} s")
            time.sleep(0.3)


class DevTools:
    """One page's DevTools websocket: numbered commands, answers matched by id."""

    def __init__(self, ws_url):
        self.ws = websockets.sync.client.connect(ws_url, max_size=None, open_timeout=30).__enter__()
        self.next_id = 0

    def call(self, method, **params):
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=120))
            if msg.get("id") == self.next_id:
                if "error" in msg:
                    raise SystemExit(f"rerun_screenshot: {method} failed: {msg['error']}")
                return msg.get("result", {})


def distinct_colours(png_path):
    from PIL import Image

    with Image.open(png_path) as im:
        return len(set(im.convert("RGB").get_flattened_data()))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("rrd")
    ap.add_argument("out")
    ap.add_argument("--width", type=int, default=1600)
    ap.add_argument("--height", type=int, default=1000)
    ap.add_argument("--wait", type=float, default=600.0)
    ap.add_argument("--settle", type=float, default=30.0)
    ap.add_argument("--chromium", default="chromium")
    args = ap.parse_args()
    if not os.path.isfile(args.rrd):
        raise SystemExit(f"rerun_screenshot: no recording at {args.rrd}")
    rerun = os.path.join(os.path.dirname(sys.executable), "rerun")
    web_port, grpc_port, devtools_port = free_port(), free_port(), free_port()
    procs = []
    profile = tempfile.mkdtemp(prefix="rerun-screenshot-")
    try:
        # Own process groups: pip's `rerun` wraps the real server, which must stop with it.
        viewer = subprocess.Popen(
            [rerun, "--serve-web", "--web-viewer-port", str(web_port), "--port", str(grpc_port), args.rrd],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
            env=dict(os.environ, RERUN_ANALYTICS="0"),
        )
        procs.append(viewer)
        wait_http(f"http://127.0.0.1:{web_port}/", 60)
        proxy = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        page_url = f"http://127.0.0.1:{web_port}/?url={urllib.request.quote(proxy, safe='')}&renderer=webgl"
        chromium = subprocess.Popen(
            [
                args.chromium, "--headless=new", "--no-sandbox", "--disable-gpu-sandbox", "--no-first-run",
                "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
                f"--window-size={args.width},{args.height}", f"--remote-debugging-port={devtools_port}",
                f"--user-data-dir={profile}", "about:blank",
            ],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        )
        procs.append(chromium)
        targets = json.loads(wait_http(f"http://127.0.0.1:{devtools_port}/json/list", 60))
        page = next(t for t in targets if t.get("type") == "page")
        tools = DevTools(page["webSocketDebuggerUrl"])
        tools.call("Emulation.setDeviceMetricsOverride", width=args.width, height=args.height, deviceScaleFactor=1, mobile=False)
        tools.call("Page.enable")
        tools.call("Page.navigate", url=page_url)
        # The viewer ingests the file a little per frame, and SwiftShader frames are slow:
        # capture every few seconds until two captures agree (the time cursor, following the
        # data, has reached the last step and nothing moves), or until --wait runs out.
        start, previous, png, same_since = time.monotonic(), None, None, None
        time.sleep(min(15.0, args.wait))
        while True:
            png = base64.b64decode(tools.call("Page.captureScreenshot", format="png")["data"])
            now = time.monotonic()
            same_since = (same_since or now) if png == previous else None
            if (same_since is not None and now - same_since >= args.settle) or now - start > args.wait:
                break
            previous = png
            time.sleep(5.0)
        with open(args.out, "wb") as f:
            f.write(png)
    finally:
        for p in reversed(procs):
            try:
                os.killpg(p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
    print(json.dumps({"out": args.out, "bytes": os.path.getsize(args.out), "distinct_colours": distinct_colours(args.out)}))


if __name__ == "__main__":
    main()
