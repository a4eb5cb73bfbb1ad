"""A small headless-Chromium driver for tests: load a page, evaluate JavaScript, take a screenshot.

It speaks the Chrome DevTools Protocol over Chromium's remote-debugging *pipe* (``--remote-debugging-pipe``:
file descriptors 3 and 4, NUL-terminated JSON messages), so it opens no TCP port and needs no package
beyond the standard library. Chromium runs in its own process group with a fresh, empty profile and is
ended by its PID (the group it leads) when the context exits.

    with Browser() as browser:
        page = browser.open(Path("report.html").as_uri())
        rows = page.evaluate("document.querySelectorAll('table tbody tr').length")
        page.screenshot(tmp_path / "report.png")

``find_chromium()`` returns None where no Chromium is installed (Debian: ``apt-get install chromium``);
tests skip only then.
"""

from __future__ import annotations

import base64
import contextlib
import fcntl
import json
import os
import select
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path
from types import TracebackType
from typing import Any

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "chrome")
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-dev-shm-usage", "--hide-scrollbars", "--mute-audio", "--remote-debugging-pipe")


class BrowserError(RuntimeError):
    """Chromium did not start, a DevTools command failed, or an answer did not come in time."""


def find_chromium() -> str | None:
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


def _high_fd(fd: int) -> int:
    """The same pipe end at a number >= 10 (close-on-exec), the original closed: the child's dup2 onto 3
    and 4 then always copies (a dup2 of an fd onto its own number would keep its close-on-exec flag)."""
    high = fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10)
    os.close(fd)
    return high


class Browser:
    """One headless Chromium, driven over the DevTools pipe."""

    def __init__(self, *, chromium: str | None = None, width: int = 1280, height: int = 900,
                 timeout_s: float = 60.0) -> None:
        exe = chromium or find_chromium()
        if exe is None:
            raise BrowserError("no Chromium found (Debian: apt-get install chromium)")
        self.timeout_s = timeout_s
        self._profile = tempfile.mkdtemp(prefix="cdp-profile-")
        to_child_r, self._to_child = (_high_fd(fd) for fd in os.pipe())
        self._from_child, from_child_w = (_high_fd(fd) for fd in os.pipe())

        def fds() -> None:
            """The child's fd 3 reads our commands, its fd 4 writes the answers. (os.pipe's own fds are not
            inheritable, so with close_fds=False only these two, made by dup2, cross the exec.)"""
            os.dup2(to_child_r, 3)
            os.dup2(from_child_w, 4)

        self._stderr = tempfile.TemporaryFile()  # noqa: SIM115 - closed in close()
        try:
            self.proc = subprocess.Popen(
                [exe, *FLAGS, f"--user-data-dir={self._profile}", f"--window-size={width},{height}", "about:blank"],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=self._stderr,
                close_fds=False, preexec_fn=fds, start_new_session=True)
        finally:
            os.close(to_child_r)
            os.close(from_child_w)
        self._buf = b""
        self._next_id = 0
        self._events: list[dict[str, Any]] = []

    # --- the protocol -------------------------------------------------------------------------------
    def _send(self, method: str, params: dict[str, Any] | None = None, session: str | None = None) -> int:
        self._next_id += 1
        msg: dict[str, Any] = {"id": self._next_id, "method": method, "params": params or {}}
        if session is not None:
            msg["sessionId"] = session
        os.write(self._to_child, json.dumps(msg).encode() + b"\0")
        return self._next_id

    def _read_message(self, deadline: float) -> dict[str, Any]:
        while b"\0" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise BrowserError("no answer from Chromium in time" + self._stderr_tail())
            ready, _, _ = select.select([self._from_child], [], [], left)
            if ready:
                chunk = os.read(self._from_child, 1 << 20)
                if not chunk:
                    raise BrowserError("Chromium closed the DevTools pipe" + self._stderr_tail())
                self._buf += chunk
        raw, self._buf = self._buf.split(b"\0", 1)
        message: dict[str, Any] = json.loads(raw)
        return message

    def call(self, method: str, params: dict[str, Any] | None = None, session: str | None = None) -> dict[str, Any]:
        """Send one command and wait for its answer (events that arrive meanwhile are kept)."""
        mid = self._send(method, params, session)
        deadline = time.monotonic() + self.timeout_s
        while True:
            msg = self._read_message(deadline)
            if msg.get("id") == mid:
                if "error" in msg:
                    raise BrowserError(f"{method}: {msg['error']}")
                result: dict[str, Any] = msg.get("result", {})
                return result
            if "method" in msg:
                self._events.append(msg)

    def wait_event(self, method: str, session: str | None = None, timeout_s: float | None = None) -> dict[str, Any]:
        """The next event ``method`` (of ``session``), including one that came during an earlier call."""
        deadline = time.monotonic() + (timeout_s or self.timeout_s)
        while True:
            for i, ev in enumerate(self._events):
                if ev.get("method") == method and (session is None or ev.get("sessionId") == session):
                    return self._events.pop(i)
            msg = self._read_message(deadline)
            if "method" in msg:
                self._events.append(msg)

    def open(self, url: str) -> Page:
        """A new tab at ``url``, after its load event."""
        target = self.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = self.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        page = Page(self, session)
        self.call("Page.enable", session=session)
        self.call("Runtime.enable", session=session)
        nav = self.call("Page.navigate", {"url": url}, session=session)
        if nav.get("errorText"):
            raise BrowserError(f"navigate {url}: {nav['errorText']}")
        self.wait_event("Page.loadEventFired", session=session)
        return page

    def _stderr_tail(self) -> str:
        with contextlib.suppress(OSError):
            self._stderr.seek(0)
            text = self._stderr.read().decode(errors="replace").strip()
            return f" (Chromium's stderr: {text[-800:]})" if text else ""
        return ""

    # --- lifetime -----------------------------------------------------------------------------------
    def close(self) -> None:
        """End Chromium (its process group, by the PID that leads it) and remove the profile."""
        with contextlib.suppress(BrowserError, OSError):
            if self.proc.poll() is None:
                self._send("Browser.close")
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=10)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signal.SIGKILL)     # helpers it left in its group
        for fd in (self._to_child, self._from_child):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._stderr.close()
        shutil.rmtree(self._profile, ignore_errors=True)

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


class Page:
    """One tab."""

    def __init__(self, browser: Browser, session: str) -> None:
        self.browser = browser
        self.session = session

    def evaluate(self, expression: str) -> Any:
        """The JSON value of a JavaScript expression (a promise is awaited); BrowserError if it throws."""
        res = self.browser.call("Runtime.evaluate", {"expression": expression, "returnByValue": True,
                                                     "awaitPromise": True}, session=self.session)
        if "exceptionDetails" in res:
            raise BrowserError(f"{expression[:80]!r} threw: {res['exceptionDetails'].get('text')} "
                               f"{res['exceptionDetails'].get('exception', {}).get('description', '')}")
        return res.get("result", {}).get("value")

    def wait_for(self, expression: str, timeout_s: float = 10.0) -> Any:
        """Poll ``expression`` until it is truthy; its value (BrowserError after ``timeout_s``)."""
        deadline = time.monotonic() + timeout_s
        while True:
            value = self.evaluate(expression)
            if value:
                return value
            if time.monotonic() > deadline:
                raise BrowserError(f"{expression[:80]!r} still false after {timeout_s} s")
            time.sleep(0.1)

    def screenshot(self, path: Path, full_page: bool = True) -> Path:
        """A PNG of the page (the whole page when ``full_page``), written to ``path``."""
        params: dict[str, Any] = {"format": "png"}
        if full_page:
            metrics = self.browser.call("Page.getLayoutMetrics", session=self.session)
            size = metrics.get("cssContentSize") or metrics["contentSize"]
            params.update(captureBeyondViewport=True,
                          clip={"x": 0, "y": 0, "width": size["width"], "height": min(size["height"], 16000),
                                "scale": 1})
        data = self.browser.call("Page.captureScreenshot", params, session=self.session)["data"]
        path.write_bytes(base64.b64decode(data))
        return path

    def images(self) -> list[dict[str, Any]]:
        """Every <img>: its id, whether it loaded, and its natural size (0 x 0: it did not decode)."""
        value: list[dict[str, Any]] = self.evaluate(
            "Array.from(document.images).map(i => ({id: i.id, src: i.src.slice(0, 40), complete: i.complete, "
            "width: i.naturalWidth, height: i.naturalHeight}))")
        return value

    def resources(self) -> list[str]:
        """URLs of every resource the page fetched (a self-contained page fetches none from a network)."""
        value: list[str] = self.evaluate("performance.getEntriesByType('resource').map(e => e.name)")
        return value
