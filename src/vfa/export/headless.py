"""A headless Chromium driven over the DevTools protocol on a pipe (``--remote-debugging-pipe``:
NUL-terminated JSON on file descriptors 3 and 4; stdlib only), for screenshots of ``viewer.html``
and the browser tests. Needs a ``chromium`` (Debian: ``apt-get install chromium``) or
``google-chrome`` on the PATH, or its path in ``VFA_CHROMIUM``; WebGL runs on SwiftShader (CPU)."""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import tempfile
import time

__all__ = ["find_chromium", "HeadlessBrowser"]


def find_chromium() -> str | None:
    """The Chromium executable, or None."""
    env = os.environ.get("VFA_CHROMIUM")
    if env:
        return env if shutil.which(env) or os.path.isfile(env) else None
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable", "chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


class HeadlessBrowser:
    """``with HeadlessBrowser() as b: b.open(url, 256, 256); b.wait_title("vfa-ready"); png = b.screenshot()``"""

    def __init__(self, executable: str | None = None, timeout: float = 60.0):
        self.executable = executable or find_chromium()
        if self.executable is None:
            raise RuntimeError("no chromium found (apt-get install chromium, or set VFA_CHROMIUM)")
        self.timeout = timeout
        self._id = 0
        self._buf = b""
        self.session = None

    def __enter__(self):
        self._profile = tempfile.mkdtemp(prefix="vfa-chromium-")
        r_ours, w_theirs = os.pipe()  # chromium writes to fd 4
        r_theirs, w_ours = os.pipe()  # chromium reads from fd 3
        args = [self.executable, "--headless", "--no-sandbox", "--remote-debugging-pipe",
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
                "--autoplay-policy=no-user-gesture-required", "--hide-scrollbars", "--mute-audio",
                "--no-first-run", "--no-default-browser-check", "--disable-extensions",
                "--force-device-scale-factor=1", f"--user-data-dir={self._profile}", "about:blank"]

        def child_fds():  # fds 3 and 4 in the child; every other pipe end is close-on-exec
            a, b = os.dup(r_theirs), os.dup(w_theirs)  # dup2 onto the same number would keep close-on-exec
            os.dup2(a, 3)
            os.dup2(b, 4)

        self.proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL, preexec_fn=child_fds, close_fds=False)
        os.close(r_theirs)
        os.close(w_theirs)
        self._r, self._w = r_ours, w_ours
        target = self.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        self.session = self.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        self.call("Page.enable", session=True)
        self.call("Runtime.enable", session=True)
        return self

    def __exit__(self, *exc):
        try:
            self.call("Browser.close", timeout=5)
        except Exception:  # noqa: BLE001 - it may be gone already
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        for fd in (self._r, self._w):
            try:
                os.close(fd)
            except OSError:
                pass
        shutil.rmtree(self._profile, ignore_errors=True)

    # ------------------------------------------------------------------ protocol
    def call(self, method: str, params: dict | None = None, session: bool = False, timeout: float | None = None):
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = self.session
        os.write(self._w, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + (timeout or self.timeout)
        while True:
            reply = self._read(deadline)
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})

    def _read(self, deadline: float) -> dict:
        import select

        while b"\0" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("chromium did not answer in time")
            ready, _, _ = select.select([self._r], [], [], left)
            if ready:
                chunk = os.read(self._r, 1 << 20)
                if not chunk:
                    raise RuntimeError("chromium closed the pipe")
                self._buf += chunk
        raw, _, self._buf = self._buf.partition(b"\0")
        return json.loads(raw)

    # ------------------------------------------------------------------ page
    def open(self, url: str, width: int, height: int) -> None:
        self.call("Emulation.setDeviceMetricsOverride",
                  {"width": int(width), "height": int(height), "deviceScaleFactor": 1, "mobile": False}, session=True)
        self.call("Page.navigate", {"url": url}, session=True)

    def evaluate(self, expression: str, await_promise: bool = False):
        r = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True,
                                           "awaitPromise": await_promise}, session=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"page error: {r['exceptionDetails'].get('text')}")
        return r.get("result", {}).get("value")

    def wait_title(self, prefix: str = "vfa-", timeout: float | None = None) -> str:
        """Poll ``document.title`` until it starts with ``prefix``; returns it."""
        deadline = time.monotonic() + (timeout or self.timeout)
        while time.monotonic() < deadline:
            title = self.evaluate("document.title") or ""
            if title.startswith(prefix):
                return title
            time.sleep(0.1)
        raise TimeoutError(f"the page did not become ready (title {title!r})")

    def screenshot(self) -> bytes:
        """PNG bytes of the viewport."""
        return base64.b64decode(self.call("Page.captureScreenshot", {"format": "png"}, session=True)["data"])
