"""A minimal headless-Chromium driver over the DevTools protocol (CDP), for tests that look at a page.

    with Browser.start() as browser:          # Chromium from the Debian package, killed by PID on exit
        page = browser.open("file:///.../report.html")
        n = page.evaluate("document.querySelectorAll('img').length")
        page.screenshot(tmp_path / "report.png")

The protocol runs over ``--remote-debugging-pipe`` (JSON messages separated by NUL bytes on file
descriptors 3 and 4 of the browser): no port, no websocket library, no network. Chromium runs in its own
process group with a fresh, empty profile directory; leaving the context closes it (``Browser.close``)
and then kills the group by its PID, so no renderer or GPU process outlives the test.
:func:`chromium_path` is None where Chromium is not installed (tests skip on that, naming the package).
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import shutil
import signal
import subprocess
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--hide-scrollbars", "--mute-audio", "--remote-debugging-pipe")


def chromium_path() -> str | None:
    """The Chromium binary (Debian: ``apt-get install chromium``), or None."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


class CdpError(RuntimeError):
    """The browser answered a command with an error, or did not answer in time."""


class Browser:
    """One headless Chromium process and its CDP pipe."""

    def __init__(self, proc: subprocess.Popen[bytes], to_browser: int, from_browser: int, profile: Path) -> None:
        self.proc = proc
        self._out = to_browser
        self._in = from_browser
        self._profile = profile
        self._next_id = 0
        self._buffer = b""
        self._events: list[dict[str, Any]] = []

    @classmethod
    @contextlib.contextmanager
    def start(cls, *, width: int = 1280, height: int = 900, timeout_s: float = 30.0) -> Iterator[Browser]:
        exe = chromium_path()
        if exe is None:
            raise FileNotFoundError("chromium not found (Debian: apt-get install -y chromium)")
        profile = Path(tempfile.mkdtemp(prefix="cdp-profile-"))
        r_cmd, w_cmd = os.pipe()          # we write commands, the browser reads fd 3
        r_ans, w_ans = os.pipe()          # the browser writes answers on fd 4, we read

        def child_fds() -> None:           # (in the child, before exec: the pipe ends become fds 3 and 4)
            a, b = os.dup(r_cmd), os.dup(w_ans)
            os.dup2(a, 3)
            os.dup2(b, 4)

        # close_fds=False: the child's own fds 3 and 4 must survive (every other fd of ours is
        # non-inheritable, PEP 446, so nothing else leaks into the browser)
        proc = subprocess.Popen(
            [exe, *FLAGS, f"--user-data-dir={profile}", f"--window-size={width},{height}", "about:blank"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            close_fds=False, preexec_fn=child_fds, start_new_session=True)
        os.close(r_cmd)
        os.close(w_ans)
        browser = cls(proc, w_cmd, r_ans, profile)
        browser.timeout_s = timeout_s
        try:
            browser.call("Browser.getVersion")
            yield browser
        finally:
            browser.close()

    timeout_s: float = 30.0

    # --- the protocol -----------------------------------------------------------------------------------
    def call(self, method: str, params: dict[str, Any] | None = None, session: str | None = None,
             timeout_s: float | None = None) -> dict[str, Any]:
        """Send one command and return its result (CdpError on an error answer or a timeout)."""
        self._next_id += 1
        ident = self._next_id
        msg: dict[str, Any] = {"id": ident, "method": method, "params": params or {}}
        if session is not None:
            msg["sessionId"] = session
        os.write(self._out, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + (timeout_s if timeout_s is not None else self.timeout_s)
        while True:
            for reply in self._read(deadline):
                if reply.get("id") == ident:
                    if "error" in reply:
                        raise CdpError(f"{method}: {reply['error']}")
                    return dict(reply.get("result", {}))
                self._events.append(reply)

    def wait_event(self, method: str, session: str | None = None, timeout_s: float | None = None) -> dict[str, Any]:
        """The next event ``method`` (of ``session``), including one that arrived already."""
        deadline = time.monotonic() + (timeout_s if timeout_s is not None else self.timeout_s)
        while True:
            for i, ev in enumerate(self._events):
                if ev.get("method") == method and (session is None or ev.get("sessionId") == session):
                    return dict(self._events.pop(i).get("params", {}))
            self._events += self._read(deadline)

    def _read(self, deadline: float) -> list[dict[str, Any]]:
        import select

        while b"\0" not in self._buffer:
            left = deadline - time.monotonic()
            if left <= 0:
                raise CdpError("no answer from the browser in time")
            ready, _, _ = select.select([self._in], [], [], left)
            if ready:
                chunk = os.read(self._in, 1 << 20)
                if not chunk:
                    raise CdpError(f"the browser closed its pipe (exit code {self.proc.poll()})")
                self._buffer += chunk
        *messages, self._buffer = self._buffer.split(b"\0")
        return [json.loads(m) for m in messages if m]

    # --- pages ------------------------------------------------------------------------------------------
    def open(self, url: str, *, width: int = 1280, height: int = 900) -> Page:
        """A new tab at ``url``, returned once its load event fired."""
        target = self.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = self.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        page = Page(self, session)
        page.call("Page.enable")
        page.call("Runtime.enable")
        page.call("Emulation.setDeviceMetricsOverride",
                  {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False})
        nav = page.call("Page.navigate", {"url": url})
        if nav.get("errorText"):
            raise CdpError(f"navigating to {url}: {nav['errorText']}")
        self.wait_event("Page.loadEventFired", session)
        return page

    def close(self) -> None:
        """Close the browser and kill its process group (by the PID this object started)."""
        with contextlib.suppress(OSError, CdpError, ValueError):
            self.call("Browser.close", timeout_s=3.0)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=3.0)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=5.0)
        for fd in (self._out, self._in):
            with contextlib.suppress(OSError):
                os.close(fd)
        shutil.rmtree(self._profile, ignore_errors=True)


class Page:
    """One tab, attached over a flat CDP session."""

    def __init__(self, browser: Browser, session: str) -> None:
        self.browser = browser
        self.session = session

    def call(self, method: str, params: dict[str, Any] | None = None) -> dict[str, Any]:
        return self.browser.call(method, params, session=self.session)

    def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression (promises awaited; CdpError on an exception)."""
        res = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True, "awaitPromise": True})
        if "exceptionDetails" in res:
            raise CdpError(f"{expression!r}: {res['exceptionDetails'].get('text')} "
                           f"{res['exceptionDetails'].get('exception', {}).get('description', '')}")
        return res.get("result", {}).get("value")

    def screenshot(self, path: Path, *, full_page: bool = True) -> Path:
        """A PNG of the page (the whole page, or the viewport)."""
        params: dict[str, Any] = {"format": "png"}
        if full_page:
            metrics = self.call("Page.getLayoutMetrics")
            size = metrics.get("cssContentSize") or metrics["contentSize"]
            params.update(captureBeyondViewport=True,
                          clip={"x": 0, "y": 0, "width": size["width"], "height": size["height"], "scale": 1})
        data = self.call("Page.captureScreenshot", params)["data"]
        path = Path(path)
        path.write_bytes(base64.b64decode(data))
        return path
