"""Headless Chromium driven over the DevTools protocol on a pipe (no port, no websocket, no network).

:class:`OfflineBrowser` opens a page with every way out of the machine shut and recorded:

- the page's network is emulated offline and every request is paused (the protocol's ``Fetch`` domain): a
  ``file:`` / ``data:`` / ``blob:`` one goes on, any other is recorded and failed, so it never leaves;
- every request the page starts is recorded too (``Network.requestWillBeSent``), whatever its scheme;
- the browser itself has a proxy that does not exist, host names that do not resolve and its background
  services (updates, sync, safe browsing) off, in case anything slips past the page's hooks.

``leaks()`` lists the requests that would have left. Debian's ``chromium`` package is what CI installs
(``.ci/run``); its WebGL runs on SwiftShader, the CPU renderer, so no GPU is needed.
"""

from __future__ import annotations

import base64
import fcntl
import json
import os
import shutil
import subprocess
import tempfile
import time

import numpy as np

LOCAL_SCHEMES = ("file:", "data:", "blob:", "about:")
CHROMIUM_NAMES = ("chromium", "chromium-headless-shell", "chromium-browser", "google-chrome")


def find_chromium() -> str | None:
    return next((p for p in map(shutil.which, CHROMIUM_NAMES) if p), None)


class OfflineBrowser:
    """One headless Chromium and one page; ``with OfflineBrowser() as b: b.open(url)``."""

    def __init__(self, width: int = 1400, height: int = 800, timeout: float = 120.0):
        self.width, self.height, self.timeout = width, height, timeout
        self.requests: list[str] = []  # every URL the page asked for
        self.blocked: list[str] = []  # those failed at the pause (not file/data/blob)
        self._id, self._buf, self._events = 0, b"", []

    # ------------------------------------------------------------------------- process and protocol

    def __enter__(self) -> OfflineBrowser:
        exe = find_chromium()
        if exe is None:
            raise FileNotFoundError("no chromium on PATH")
        self._profile = tempfile.mkdtemp(prefix="fr3d-chromium-")
        to_child_r, self._to_child = os.pipe()
        self._from_child, from_child_w = os.pipe()

        def fds():  # the protocol pipe: the browser reads commands on fd 3 and answers on fd 4
            r, w = (fcntl.fcntl(fd, fcntl.F_DUPFD, 10) for fd in (to_child_r, from_child_w))  # clear of 3 and 4
            os.dup2(r, 3)
            os.dup2(w, 4)

        args = [exe, "--headless", "--remote-debugging-pipe", f"--user-data-dir={self._profile}",
                "--no-sandbox", "--no-first-run", "--no-default-browser-check", "--disable-extensions",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--disable-default-apps", "--disable-domain-reliability", "--disable-client-side-phishing-detection",
                "--metrics-recording-only", "--no-pings", "--proxy-server=http://127.0.0.1:9",
                "--proxy-bypass-list=<-loopback>", "--host-resolver-rules=MAP * ~NOTFOUND",
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--hide-scrollbars",
                f"--window-size={self.width},{self.height}", "about:blank"]
        self._proc = subprocess.Popen(args, preexec_fn=fds, pass_fds=(3, 4),
                                      stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        os.close(to_child_r)
        os.close(from_child_w)
        target = next(t for t in self.call("Target.getTargets")["targetInfos"] if t["type"] == "page")
        self._session = self.call("Target.attachToTarget", targetId=target["targetId"], flatten=True)["sessionId"]
        for method in ("Page.enable", "Network.enable", "Runtime.enable"):
            self.page(method)
        self.page("Network.emulateNetworkConditions", offline=True, latency=0, downloadThroughput=-1,
                  uploadThroughput=-1)
        self.page("Fetch.enable", patterns=[{"urlPattern": "*"}])
        self.page("Emulation.setDeviceMetricsOverride", width=self.width, height=self.height, deviceScaleFactor=1,
                  mobile=False)
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.call("Browser.close")
        except Exception:  # noqa: BLE001 - closing anyway
            pass
        try:
            self._proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        os.close(self._to_child)
        os.close(self._from_child)
        shutil.rmtree(self._profile, ignore_errors=True)

    def _send(self, method: str, params: dict, session: str | None) -> int:
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params}
        if session:
            msg["sessionId"] = session
        os.write(self._to_child, json.dumps(msg).encode() + b"\0")
        return self._id

    def _read(self) -> dict:
        while b"\0" not in self._buf:
            chunk = os.read(self._from_child, 1 << 20)
            if not chunk:
                raise RuntimeError("chromium closed the DevTools pipe")
            self._buf += chunk
        raw, self._buf = self._buf.split(b"\0", 1)
        msg = json.loads(raw)
        if "method" in msg:
            self._on_event(msg)
        return msg

    def _on_event(self, msg: dict) -> None:
        m, p = msg["method"], msg.get("params", {})
        if m == "Network.requestWillBeSent":
            self.requests.append(p["request"]["url"])
        elif m == "Fetch.requestPaused":  # answered at once, while reading, so a page never waits on us
            url = p["request"]["url"]
            if url.startswith(LOCAL_SCHEMES):
                self._send("Fetch.continueRequest", {"requestId": p["requestId"]}, msg.get("sessionId"))
            else:
                self.blocked.append(url)
                self._send("Fetch.failRequest", {"requestId": p["requestId"], "errorReason": "InternetDisconnected"},
                           msg.get("sessionId"))
        self._events.append(m)

    def call(self, method: str, session: str | None = None, **params) -> dict:
        want = self._send(method, params, session)
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline:
            msg = self._read()
            if msg.get("id") == want:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
        raise TimeoutError(method)

    def page(self, method: str, **params) -> dict:
        return self.call(method, self._session, **params)

    # ------------------------------------------------------------------------------------ the page

    def open(self, url: str) -> None:
        """Navigate and wait for the load event."""
        self._events.clear()
        self.page("Page.navigate", url=url)
        deadline = time.monotonic() + self.timeout
        while "Page.loadEventFired" not in self._events:
            if time.monotonic() > deadline:
                raise TimeoutError(f"{url} did not load")
            self._read()

    def evaluate(self, expression: str):
        r = self.page("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expression}: {r['exceptionDetails']}")
        return r["result"].get("value")

    def wait_for(self, expression: str, timeout: float | None = None) -> None:
        deadline = time.monotonic() + (timeout or self.timeout)
        while not self.evaluate(f"Boolean({expression})"):
            if time.monotonic() > deadline:
                raise TimeoutError(f"never true: {expression}")
            time.sleep(0.25)

    def screenshot(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB of the viewport."""
        import cv2

        png = base64.b64decode(self.page("Page.captureScreenshot", format="png")["data"])
        return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]

    def leaks(self) -> list[str]:
        """Requests that would have left the machine: any the page asked for that was not local."""
        return sorted({u for u in self.requests + self.blocked if not u.startswith(LOCAL_SCHEMES)})


def canvas_stats(shot: np.ndarray, box: dict) -> dict:
    """How much a screenshot's region (``box``: x, y, width, height in CSS pixels) holds besides its background
    (the region's most common colour): the fraction of pixels far from it and the number of distinct colours."""
    x0, y0 = int(box["x"]), int(box["y"])
    region = shot[y0 : y0 + int(box["height"]), x0 : x0 + int(box["width"])].reshape(-1, 3).astype(int)
    colours, counts = np.unique(region, axis=0, return_counts=True)
    background = colours[counts.argmax()]
    far = np.abs(region - background).sum(1) > 60
    return {"foreground": float(far.mean()), "colours": int(len(colours)), "pixels": int(len(region))}
