"""A screenshot of a web page after it has run for a while, in headless Chromium (Debian's ``chromium``), driven over
the DevTools protocol on a pipe (``--remote-debugging-pipe``: no websocket library, no port). The rerun web viewer
is a WebAssembly app: Chromium's own ``--screenshot`` shoots at load, before the app has even compiled.

    python -m lapnav.viewer.screenshot URL OUT.png [--wait 20] [--size 1600x900]

WebGL comes from SwiftShader (``--use-angle=swiftshader``): no GPU or display is needed.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--use-angle=swiftshader",  # WebGL in software (the viewer renders with wgpu's WebGL backend)
    "--enable-unsafe-swiftshader",
)


def chromium() -> str | None:
    """The Chromium executable, or None."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        p = shutil.which(name)
        if p:
            return p
    return "/usr/bin/chromium" if os.access("/usr/bin/chromium", os.X_OK) else None


@dataclass
class PageShot:
    png: bytes
    title: str = ""
    console: list[str] = field(default_factory=list)  # console messages and exceptions, in order
    webgl: str = ""  # the WebGL renderer the page gets ("" = none)


class _Pipe:
    """The DevTools protocol over Chromium's pipe: NUL-terminated JSON messages on fds 3 (in) and 4 (out)."""

    def __init__(self, w, r):
        self.w, self.r, self.n, self.buf, self.events = w, r, 0, b"", []

    def send(self, method: str, params: dict | None = None, session: str | None = None, timeout: float = 30.0):
        self.n += 1
        msg = {"id": self.n, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self.w, json.dumps(msg).encode() + b"\0")
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = self._read(end - time.monotonic())
            if m is None:
                break
            if m.get("id") == self.n:
                if "error" in m:
                    raise RuntimeError(f"{method}: {m['error']}")
                return m.get("result", {})
            self.events.append(m)
        raise TimeoutError(f"no answer to {method} in {timeout:.0f} s")

    def drain(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            m = self._read(end - time.monotonic())
            if m is not None:
                self.events.append(m)

    def _read(self, timeout: float):
        import select

        while b"\0" not in self.buf:
            ready, _, _ = select.select([self.r], [], [], max(timeout, 0.0))
            if not ready:
                return None
            chunk = os.read(self.r, 1 << 20)
            if not chunk:
                raise RuntimeError("chromium closed its DevTools pipe")
            self.buf += chunk
        raw, _, self.buf = self.buf.partition(b"\0")
        return json.loads(raw)


def shoot(url: str, wait: float = 20.0, size: tuple[int, int] = (1600, 900), exe: str | None = None) -> PageShot:
    """Open ``url`` in headless Chromium, let it run ``wait`` seconds, and return the screenshot (PNG bytes), the
    page title, its console messages and the WebGL renderer it got."""
    exe = exe or chromium()
    if exe is None:
        raise FileNotFoundError("chromium not found (Debian: apt-get install -y chromium)")
    with tempfile.TemporaryDirectory(prefix="lapnav-chromium-") as ud:
        in_r, in_w = os.pipe()  # we write, chromium reads on its fd 3
        out_r, out_w = os.pipe()  # chromium writes on its fd 4
        cmd = [
            exe,
            *CHROMIUM_FLAGS,
            f"--user-data-dir={ud}",
            f"--window-size={size[0]},{size[1]}",
            "--remote-debugging-pipe",
            "about:blank",
        ]

        def fds():  # in the child: the pipe ends as fds 3 and 4 (by way of high numbers: they may be 3 or 4)
            import fcntl

            a, b = fcntl.fcntl(in_r, fcntl.F_DUPFD, 10), fcntl.fcntl(out_w, fcntl.F_DUPFD, 10)
            os.dup2(a, 3)
            os.dup2(b, 4)

        p = subprocess.Popen(
            cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, pass_fds=(), preexec_fn=fds, close_fds=False
        )
        os.close(in_r)
        os.close(out_w)
        pipe = _Pipe(in_w, out_r)
        try:
            targets = pipe.send("Target.getTargets")["targetInfos"]
            page = next(t["targetId"] for t in targets if t["type"] == "page")
            s = pipe.send("Target.attachToTarget", {"targetId": page, "flatten": True})["sessionId"]
            for domain in ("Page", "Runtime"):
                pipe.send(f"{domain}.enable", session=s)
            w, h = size
            pipe.send(
                "Emulation.setDeviceMetricsOverride",
                {"width": w, "height": h, "deviceScaleFactor": 1, "mobile": False},
                session=s,
            )
            gl = pipe.send(  # asked on the blank page: the viewer's page may be too busy to answer soon
                "Runtime.evaluate",
                {
                    "expression": "(() => { const g = document.createElement('canvas').getContext('webgl2'); "
                    "return g ? g.getParameter(g.RENDERER) : ''; })()",
                    "returnByValue": True,
                },
                session=s,
            )
            pipe.send("Page.navigate", {"url": url}, session=s)
            pipe.drain(wait)
            # a loaded machine with a software rasterizer may take a while to produce the frame
            shot = pipe.send(
                "Page.captureScreenshot", {"format": "png", "optimizeForSpeed": True}, session=s, timeout=180
            )
            title = next(  # from the browser, not the page's (busy) main thread
                (t.get("title", "") for t in pipe.send("Target.getTargets")["targetInfos"] if t["targetId"] == page), ""
            )
            console = []
            for e in pipe.events:
                if e.get("method") == "Runtime.consoleAPICalled":
                    args = e["params"].get("args", [])
                    console.append(" ".join(str(a.get("value", a.get("description", ""))) for a in args))
                elif e.get("method") == "Runtime.exceptionThrown":
                    d = e["params"]["exceptionDetails"]
                    console.append(f"exception: {d.get('exception', {}).get('description', d.get('text', ''))}")
            return PageShot(
                base64.b64decode(shot["data"]),
                title,
                console,
                gl["result"].get("value", "") or "",
            )
        finally:
            try:
                pipe.send("Browser.close", timeout=5)
            except Exception:  # noqa: BLE001 - it is being shut down either way
                pass
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
            os.close(in_w)
            os.close(out_r)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m lapnav.viewer.screenshot", description=__doc__.split("\n\n")[0])
    ap.add_argument("url")
    ap.add_argument("out", type=Path)
    ap.add_argument("--wait", type=float, default=20.0, help="seconds the page runs before the shot")
    ap.add_argument("--size", default="1600x900", help="WIDTHxHEIGHT")
    ap.add_argument("--json", type=Path, default=None, help="also write the title, WebGL renderer and console here")
    a = ap.parse_args(argv)
    w, h = (int(x) for x in a.size.split("x"))
    shot = shoot(a.url, a.wait, (w, h))
    a.out.write_bytes(shot.png)
    if a.json is not None:
        a.json.write_text(json.dumps({"title": shot.title, "webgl": shot.webgl, "console": shot.console}) + "\n")
    print(f"{a.out}: title {shot.title!r}, WebGL {shot.webgl or 'none'}, {len(shot.console)} console messages")
    from collections import Counter

    for text, n in Counter(m[:160] for m in shot.console).most_common(8):
        print(f"  {n:6d}x {text}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
