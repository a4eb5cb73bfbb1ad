"""A minimal headless-Chromium driver over the DevTools protocol, for tests that look at a page.

``with Browser() as b: b.open(url); b.evaluate("1 + 1"); b.screenshot(path)``. Chromium (the Debian
``chromium`` package) runs headless with a fresh empty profile and speaks CDP over a pipe
(``--remote-debugging-pipe``: requests on fd 3, replies on fd 4, NUL-terminated JSON), so no debugging
port is opened. WebGL runs on SwiftShader (``--use-angle=swiftshader``). The context manager kills the
browser's process group by its PID on exit, whatever happened inside.
"""

from __future__ import annotations

import base64
import contextlib
import fcntl
import json
import os
import shutil
import signal
import subprocess
import tempfile
import threading
import time
from pathlib import Path
from types import TracebackType
from typing import Any

CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-quic", "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--use-angle=swiftshader",
                  "--enable-unsafe-swiftshader", "--disable-gpu-sandbox", "--mute-audio",
                  "--disable-features=Translate,MediaRouter,OptimizationHints")


def chromium_path() -> str | None:
    """The chromium binary, or None if it is not installed (``apt-get install -y chromium``)."""
    return shutil.which("chromium") or shutil.which("chromium-browser")


class CDPError(RuntimeError):
    """The browser answered a DevTools request with an error, or did not answer in time."""


class Browser:
    """One headless Chromium with one page; ``window_size`` in CSS pixels."""

    def __init__(self, window_size: tuple[int, int] = (1600, 1000), timeout_s: float = 30.0) -> None:
        self.window_size = window_size
        self.timeout_s = timeout_s
        self.proc: subprocess.Popen[bytes] | None = None
        self._profile: str | None = None
        self._next_id = 0
        self._session: str | None = None
        self._replies: dict[int, dict[str, Any]] = {}
        self.events: list[dict[str, Any]] = []
        self._cond = threading.Condition()
        self._reader: threading.Thread | None = None

    # --- lifecycle -----------------------------------------------------------------------------------
    def __enter__(self) -> Browser:
        exe = chromium_path()
        if exe is None:
            raise CDPError("chromium is not installed (apt-get install -y chromium)")
        self._profile = tempfile.mkdtemp(prefix="cdp-profile-")
        to_browser_r, self._to_browser = os.pipe()
        self._from_browser, from_browser_w = os.pipe()

        # The browser reads requests on its fd 3 and writes replies on its fd 4: hand it our pipe ends at
        # high numbers and let bash put them there (exec keeps the PID: the browser is the group leader).
        r, w = fcntl.fcntl(to_browser_r, fcntl.F_DUPFD, 20), fcntl.fcntl(from_browser_w, fcntl.F_DUPFD, 20)
        for fd in (to_browser_r, from_browser_w):
            os.close(fd)
        width, height = self.window_size
        argv = ["/bin/bash", "-c", f'exec "$0" "$@" 3<&{r} 4>&{w} {r}<&- {w}>&-', exe, *CHROMIUM_FLAGS,
                f"--user-data-dir={self._profile}", f"--window-size={width},{height}", "--remote-debugging-pipe",
                "about:blank"]
        try:
            self.proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                         stderr=subprocess.DEVNULL, pass_fds=(r, w), start_new_session=True)
        finally:
            os.close(r)
            os.close(w)
        self._reader = threading.Thread(target=self._read, name="cdp-reader", daemon=True)
        self._reader.start()
        try:
            targets = self.call("Target.getTargets")["targetInfos"]
            page = next(t for t in targets if t["type"] == "page")
            self._session = self.call("Target.attachToTarget", targetId=page["targetId"], flatten=True)["sessionId"]
            self.send("Page.enable")
            self.send("Runtime.enable")
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self.proc is not None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)     # the browser and its helpers, by its group's PID
            self.proc.wait(10.0)
            self.proc = None
        with contextlib.suppress(OSError):
            os.close(self._to_browser)
        if self._reader is not None:
            self._reader.join(5.0)
        with contextlib.suppress(OSError):
            os.close(self._from_browser)
        if self._profile is not None:
            shutil.rmtree(self._profile, ignore_errors=True)

    # --- the protocol ------------------------------------------------------------------------------
    def _read(self) -> None:
        buf = b""
        while True:
            try:
                chunk = os.read(self._from_browser, 1 << 16)
            except OSError:
                chunk = b""
            if not chunk:
                with self._cond:
                    self._cond.notify_all()
                return
            buf += chunk
            while b"\0" in buf:
                raw, buf = buf.split(b"\0", 1)
                msg = json.loads(raw)
                with self._cond:
                    if "id" in msg:
                        self._replies[msg["id"]] = msg
                    else:
                        self.events.append(msg)
                    self._cond.notify_all()

    def call(self, method: str, *, session: bool = False, timeout_s: float | None = None,
             **params: Any) -> dict[str, Any]:
        """One CDP request (to the browser, or with ``session`` to the page); its result."""
        with self._cond:
            self._next_id += 1
            msg_id = self._next_id
        msg: dict[str, Any] = {"id": msg_id, "method": method, "params": params}
        if session:
            msg["sessionId"] = self._session
        os.write(self._to_browser, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        with self._cond:
            while msg_id not in self._replies:
                left = deadline - time.monotonic()
                if left <= 0 or (self.proc is not None and self.proc.poll() is not None):
                    raise CDPError(f"no reply to {method} within {self.timeout_s:.0f} s")
                self._cond.wait(min(left, 0.5))
            reply = self._replies.pop(msg_id)
        if "error" in reply:
            raise CDPError(f"{method}: {reply['error']}")
        return dict(reply.get("result", {}))

    def send(self, method: str, **params: Any) -> dict[str, Any]:
        """A request to the page."""
        return self.call(method, session=True, **params)

    # --- what tests use ----------------------------------------------------------------------------
    def open(self, url: str, timeout_s: float | None = None) -> None:
        """Navigate and wait for the page's load event."""
        with self._cond:
            self.events.clear()
        self.send("Page.navigate", url=url)
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        with self._cond:
            while not any(e.get("method") == "Page.loadEventFired" for e in self.events):
                left = deadline - time.monotonic()
                if left <= 0:
                    raise CDPError(f"{url} did not load within {self.timeout_s:.0f} s")
                self._cond.wait(min(left, 0.5))

    def evaluate(self, js: str, timeout_s: float | None = None) -> Any:
        """The value of a JavaScript expression in the page (awaited if it is a promise)."""
        res = self.call("Runtime.evaluate", session=True, timeout_s=timeout_s, expression=js, returnByValue=True,
                        awaitPromise=True)
        if "exceptionDetails" in res:
            raise CDPError(f"{js[:80]!r}: {res['exceptionDetails'].get('exception', res['exceptionDetails'])}")
        return res["result"].get("value")

    def wait_for(self, js: str, timeout_s: float = 60.0, poll_s: float = 0.25) -> Any:
        """Poll a JavaScript expression until it is truthy; its value (CDPError after ``timeout_s``)."""
        deadline = time.monotonic() + timeout_s
        while True:
            value = self.evaluate(js)
            if value:
                return value
            if time.monotonic() > deadline:
                raise CDPError(f"{js[:80]!r} still falsy after {timeout_s:.0f} s")
            time.sleep(poll_s)

    def screenshot(self, path: Path) -> Path:
        """A PNG of the page as it is now."""
        data = self.send("Page.captureScreenshot", format="png")["data"]
        path.write_bytes(base64.b64decode(data))
        return path

    def console(self) -> list[str]:
        """The page's console messages so far."""
        with self._cond:
            return [" ".join(str(a.get("value", a.get("description", ""))) for a in e["params"].get("args", []))
                    for e in self.events if e.get("method") == "Runtime.consoleAPICalled"]
