"""A minimal headless-Chromium driver over the DevTools protocol (CDP), for tests that look at a page.

    with Browser.start() as browser:          # Chromium from the Debian package, killed by PID on exit
        page = browser.open(Path("report.html").resolve().as_uri())
        n = page.evaluate("document.querySelectorAll('img').length")
        page.wait_for("document.fonts.status === 'loaded'")
        images = page.images()                # every <img>: loaded? natural size?
        page.screenshot(tmp_path / "report.png")

The protocol runs over ``--remote-debugging-pipe`` (JSON messages separated by NUL bytes on file
descriptors 3 and 4 of the browser): no port, no websocket library, no network. Chromium runs in its own
process group with a fresh, empty profile directory; leaving the context closes it (``Browser.close``)
and then kills the group by its PID, so no renderer or GPU process outlives the test. Its stderr is kept
in a temporary file and its tail is quoted when the browser stops answering.

:func:`chromium_path` is None where Chromium is not installed; :func:`need_chromium` skips a test then
(fails it under CI, whose .ci/run installs the Debian package).

``Browser.start(webgl=True)`` runs WebGL on SwiftShader (``--use-angle=swiftshader``), for the Rerun web
viewer's wasm app; :meth:`Page.wait_for` polls an expression until such an app is ready (a load event
fires long before it is).

Imported as ``tests.browser_cdp`` (pyproject's pytest ``pythonpath = ["."]``).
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
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

FLAGS = ("--headless", "--no-sandbox", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-dev-shm-usage", "--hide-scrollbars", "--mute-audio", "--remote-debugging-pipe",
         "--disable-features=Translate,MediaRouter,OptimizationHints")
NO_GPU_FLAGS = ("--disable-gpu",)
WEBGL_FLAGS = ("--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--disable-gpu-sandbox")
CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "chrome")


def chromium_path() -> str | None:
    """The Chromium binary (Debian: ``apt-get install chromium``), or None."""
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


def need_chromium() -> None:
    """Skip the calling test where Chromium is not installed; fail it under CI (where it must be)."""
    import pytest

    if chromium_path() is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is not installed (.ci/run installs the Debian package)")
        pytest.skip("chromium not installed (apt-get install -y chromium)")


class CdpError(RuntimeError):
    """Chromium did not start, answered a command with an error, or did not answer in time."""


def _high_fd(fd: int) -> int:
    """The same pipe end at a number >= 10 (close-on-exec), the original closed: the child's dup2 onto 3
    and 4 then always copies (a dup2 of an fd onto its own number would keep its close-on-exec flag, and
    a pipe end already sitting on 3 or 4 could be overwritten by the other dup2)."""
    high = fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10)
    os.close(fd)
    return high


class Browser:
    """One headless Chromium process and its CDP pipe."""

    timeout_s: float = 30.0

    def __init__(self, proc: subprocess.Popen[bytes], to_browser: int, from_browser: int, profile: Path,
                 stderr: IO[bytes]) -> None:
        self.proc = proc
        self._out = to_browser
        self._in = from_browser
        self._profile = profile
        self._stderr = stderr
        self._next_id = 0
        self._buffer = b""
        self._events: list[dict[str, Any]] = []

    @classmethod
    @contextlib.contextmanager
    def start(cls, *, width: int = 1280, height: int = 900, timeout_s: float = 30.0,
              chromium: str | None = None, webgl: bool = False) -> Iterator[Browser]:
        """A headless Chromium (killed with its process group on leaving); ``webgl``: WebGL on SwiftShader."""
        exe = chromium or chromium_path()
        if exe is None:
            raise FileNotFoundError("chromium not found (Debian: apt-get install -y chromium)")
        profile = Path(tempfile.mkdtemp(prefix="cdp-profile-"))
        r_cmd, w_cmd = (_high_fd(fd) for fd in os.pipe())   # we write commands, the browser reads fd 3
        r_ans, w_ans = (_high_fd(fd) for fd in os.pipe())   # the browser writes answers on fd 4, we read

        def child_fds() -> None:           # (in the child, before exec: the pipe ends become fds 3 and 4)
            os.dup2(r_cmd, 3)
            os.dup2(w_ans, 4)

        stderr = tempfile.TemporaryFile()  # noqa: SIM115 - closed in close()
        # close_fds=False: the child's own fds 3 and 4 must survive (every other fd of ours is
        # non-inheritable, PEP 446, so nothing else leaks into the browser)
        try:
            proc = subprocess.Popen(
                [exe, *FLAGS, *(WEBGL_FLAGS if webgl else NO_GPU_FLAGS), f"--user-data-dir={profile}",
                 f"--window-size={width},{height}", "about:blank"],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=stderr,
                close_fds=False, preexec_fn=child_fds, start_new_session=True)
        except BaseException:
            for fd in (w_cmd, r_ans):
                os.close(fd)
            stderr.close()
            shutil.rmtree(profile, ignore_errors=True)
            raise
        finally:
            os.close(r_cmd)
            os.close(w_ans)
        browser = cls(proc, w_cmd, r_ans, profile, stderr)
        browser.timeout_s = timeout_s
        try:
            browser.call("Browser.getVersion")
            yield browser
        finally:
            browser.close()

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
                if "method" in reply:
                    self._events.append(reply)

    def wait_event(self, method: str, session: str | None = None, timeout_s: float | None = None) -> dict[str, Any]:
        """The next event ``method`` (of ``session``), including one that arrived already."""
        deadline = time.monotonic() + (timeout_s if timeout_s is not None else self.timeout_s)
        while True:
            for i, ev in enumerate(self._events):
                if ev.get("method") == method and (session is None or ev.get("sessionId") == session):
                    return dict(self._events.pop(i).get("params", {}))
            self._events += [m for m in self._read(deadline) if "method" in m]

    def _read(self, deadline: float) -> list[dict[str, Any]]:
        while b"\0" not in self._buffer:
            left = deadline - time.monotonic()
            if left <= 0:
                raise CdpError("no answer from the browser in time" + self._stderr_tail())
            ready, _, _ = select.select([self._in], [], [], left)
            if ready:
                chunk = os.read(self._in, 1 << 20)
                if not chunk:
                    raise CdpError(f"the browser closed its pipe (exit code {self.proc.poll()})"
                                   + self._stderr_tail())
                self._buffer += chunk
        *messages, self._buffer = self._buffer.split(b"\0")
        return [json.loads(m) for m in messages if m]

    def _stderr_tail(self) -> str:
        with contextlib.suppress(OSError, ValueError):
            self._stderr.seek(0)
            text = self._stderr.read().decode(errors="replace").strip()
            return f" (Chromium's stderr: {text[-800:]})" if text else ""
        return ""

    # --- pages ------------------------------------------------------------------------------------------
    def open(self, url: str, *, width: int = 1280, height: int = 900, timeout_s: float | None = None) -> Page:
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
        self.wait_event("Page.loadEventFired", session, timeout_s)
        return page

    def close(self) -> None:
        """Close the browser and kill its process group (by the PID this object started)."""
        with contextlib.suppress(OSError, CdpError, ValueError):
            if self.proc.poll() is None:
                self.call("Browser.close", timeout_s=3.0)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=3.0)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signal.SIGKILL)     # itself if still there, and helpers left in its group
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=5.0)
        for fd in (self._out, self._in):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._stderr.close()
        shutil.rmtree(self._profile, ignore_errors=True)


class Page:
    """One tab, attached over a flat CDP session."""

    def __init__(self, browser: Browser, session: str) -> None:
        self.browser = browser
        self.session = session

    def call(self, method: str, params: dict[str, Any] | None = None, timeout_s: float | None = None) -> dict[str, Any]:
        return self.browser.call(method, params, session=self.session, timeout_s=timeout_s)

    def evaluate(self, expression: str, timeout_s: float | None = None) -> Any:
        """The value of a JavaScript expression (promises awaited; CdpError on an exception)."""
        res = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True, "awaitPromise": True},
                        timeout_s)
        if "exceptionDetails" in res:
            raise CdpError(f"{expression[:80]!r}: {res['exceptionDetails'].get('text')} "
                           f"{res['exceptionDetails'].get('exception', {}).get('description', '')}")
        return res.get("result", {}).get("value")

    def wait_for(self, expression: str, timeout_s: float = 10.0, poll_s: float = 0.1) -> Any:
        """Poll ``expression`` until it is truthy and return its value (CdpError after ``timeout_s``)."""
        deadline = time.monotonic() + timeout_s
        while True:
            value = self.evaluate(expression)
            if value:
                return value
            if time.monotonic() > deadline:
                raise CdpError(f"{expression[:80]!r} still false after {timeout_s} s")
            time.sleep(poll_s)

    def console(self) -> list[str]:
        """The page's console messages received so far."""
        return [" ".join(str(a.get("value", a.get("description", ""))) for a in e.get("params", {}).get("args", []))
                for e in self.browser._events
                if e.get("method") == "Runtime.consoleAPICalled" and e.get("sessionId") == self.session]

    def images(self) -> list[dict[str, Any]]:
        """Every <img> once decoded (or failed): its id, src (first 60 characters), whether it loaded and
        its natural size (0 x 0: it did not decode)."""
        value: list[dict[str, Any]] = self.evaluate(
            "Promise.all([...document.images].map(i => i.decode().catch(() => null).then(() => "
            "({id: i.id, src: i.getAttribute('src').slice(0, 60), complete: i.complete, "
            "width: i.naturalWidth, height: i.naturalHeight}))))")
        return value

    def resources(self) -> list[str]:
        """URLs of every resource the page fetched (a self-contained page fetches none from a network)."""
        value: list[str] = self.evaluate("performance.getEntriesByType('resource').map(e => e.name)")
        return value

    def screenshot(self, path: Path, *, full_page: bool = True) -> Path:
        """A PNG of the page (the whole page, at most 16000 px tall, or the viewport)."""
        params: dict[str, Any] = {"format": "png"}
        if full_page:
            metrics = self.call("Page.getLayoutMetrics")
            size = metrics.get("cssContentSize") or metrics["contentSize"]
            params.update(captureBeyondViewport=True,
                          clip={"x": 0, "y": 0, "width": size["width"], "height": min(size["height"], 16000),
                                "scale": 1})
        data = self.call("Page.captureScreenshot", params)["data"]
        path = Path(path)
        path.write_bytes(base64.b64decode(data))
        return path
