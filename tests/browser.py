"""Check a static HTML page in a real headless Chromium: its console errors and a screenshot.

No Python packages beyond the standard library, numpy and Pillow. Chromium is driven over the
DevTools protocol on ``--remote-debugging-pipe``: the browser reads commands from its fd 3 and
writes replies and events to its fd 4, each message one JSON object ended by a NUL byte. That
needs no websocket client and no TCP port (nothing to collide with a parallel run), and the
events are structured: every console message carries its level, so warnings (WebGL performance
notes, "willReadFrequently" hints) are told apart from errors, which the ``--enable-logging``
stderr lines do not do (they print every console level as ``INFO:CONSOLE``), and Chromium's own
stderr noise (dbus, vaapi, sandbox warnings logged at ERROR) is never read at all.

Errors are what DevTools shows at level error:

- ``Runtime.exceptionThrown``: uncaught exceptions and unhandled promise rejections;
- ``Runtime.consoleAPICalled`` of type ``error`` or ``assert``: ``console.error``, failed
  ``console.assert``;
- ``Log.entryAdded`` of level ``error``: the browser's own errors, e.g. a resource that failed
  to load (``net::ERR_NAME_NOT_RESOLVED``: the page is opened with every host name unresolvable,
  so a page that is not self-contained shows it), a CSP violation.

WebGL in headless Chromium, as root in a container with no GPU: ``--use-angle=swiftshader``
with ``--enable-unsafe-swiftshader`` (the software renderer; without the second flag Chromium
falls back to it anyway but logs a deprecation and will stop doing so), ``--no-sandbox``
(Chromium refuses to start as root without it), ``--disable-dev-shm-usage`` (a container's small
/dev/shm crashes the GPU process).

Typical use::

    errors = console_errors(index.as_uri())
    assert errors == [], errors
    rgb = screenshot(index.as_uri() + "#camera=eye:1.5,0.2,0.8")
"""

from __future__ import annotations

import base64
import fcntl
import io
import json
import os
import select
import shutil
import signal
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome")

#: Flags for a headless, offline, reproducible run with software WebGL.
CHROMIUM_FLAGS = (
    "--headless",  # the "new" headless mode (the only one in Chromium >= 132)
    "--no-sandbox",  # required as root; the pages under test are our own
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist",
    "--disable-dev-shm-usage",
    "--hide-scrollbars",
    "--force-device-scale-factor=1",
    "--no-first-run",
    "--no-default-browser-check",
    "--disable-extensions",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-default-apps",
    "--mute-audio",
    "--host-resolver-rules=MAP * ~NOTFOUND",  # no network: a page must be self-contained
)

#: True once the document has loaded and every plotly graph has drawn (no promises pending).
PLOTLY_READY = """(() => {
  if (document.readyState !== 'complete') return false;
  return Array.from(document.querySelectorAll('.js-plotly-plot')).every(
    (gd) => gd._fullLayout && !(gd._promises && gd._promises.length) && !gd._transitioning);
})()"""

_TWO_FRAMES = "new Promise((r) => requestAnimationFrame(() => requestAnimationFrame(() => r(1))))"


#: plotly's notice in place of a WebGL graph when the browser gives it no WebGL context.
NO_WEBGL = "document.querySelector('.js-plotly-plot .no-webgl') !== null"


class BrowserError(RuntimeError):
    """Chromium failed to start, died, timed out, or a DevTools command failed."""


class PageNotDrawnError(BrowserError):
    """The page loaded but did not draw: ``ready`` stayed false, or plotly had no WebGL."""

    def __init__(self, message: str, errors: list[str]) -> None:
        detail = "".join(f"\n  {e}" for e in errors)
        super().__init__(message + (f"; console errors:{detail}" if errors else ""))
        self.reason = message
        self.errors = errors


def find_chromium() -> str | None:
    """The path of a Chromium or Chrome on PATH (chromium, chromium-browser, google-chrome)."""
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


def _describe_remote(obj: dict[str, Any]) -> str:
    """A console argument (a DevTools RemoteObject) as the console would print it."""
    if "value" in obj:
        value = obj["value"]
        return value if isinstance(value, str) else json.dumps(value)
    return str(obj.get("description") or obj.get("unserializableValue") or obj.get("type"))


def _where(url: str | None, line: int | None = None, column: int | None = None) -> str:
    """`` (url:line:column)``, numbered from 1 as in stack traces (DevTools counts from 0)."""
    if not url:
        return ""
    if line is None:
        return f" ({url})"
    return f" ({url}:{line + 1}:{(column or 0) + 1})"


class Page:
    """One headless Chromium with one page, driven over ``--remote-debugging-pipe``.

    Use :func:`open_page`, which starts and always stops the browser. Console errors are
    collected from before the navigation until :meth:`close`; read them with :attr:`errors`.
    """

    def __init__(self, size: tuple[int, int], timeout_s: float) -> None:
        exe = find_chromium()
        if exe is None:
            raise BrowserError("chromium is not installed (apt-get install chromium)")
        self.size = size
        self.deadline = time.monotonic() + timeout_s
        self.errors: list[str] = []
        self.events: list[dict[str, Any]] = []
        self._next_id = 0
        self._buffer = b""
        self._session: str | None = None
        self._loaded = False
        self._profile = tempfile.TemporaryDirectory(prefix="mvs-chromium-")
        self._stderr = tempfile.TemporaryFile()  # noqa: SIM115 (closed by close())
        self._pid: int | None = None
        # Our ends: write commands to _to_browser, read from _from_browser. The browser's ends
        # are first moved to fds >= 10, so that putting them on 3 and 4 cannot clobber them.
        child_in, self._to_browser = os.pipe()
        self._from_browser, child_out = os.pipe()
        fd_in = fcntl.fcntl(child_in, fcntl.F_DUPFD_CLOEXEC, 10)
        fd_out = fcntl.fcntl(child_out, fcntl.F_DUPFD_CLOEXEC, 10)
        for fd in (child_in, child_out):
            os.close(fd)
        width, height = size
        args = [
            exe,
            *CHROMIUM_FLAGS,
            f"--window-size={width},{height}",
            f"--user-data-dir={self._profile.name}",
            "--remote-debugging-pipe",
            "about:blank",
        ]
        # posix_spawn rather than subprocess: Popen cannot put an fd on a given number without
        # preexec_fn, which is unsafe once the test process has threads (numba, open3d). DUP2
        # onto another number clears close-on-exec; Python's other fds keep it (PEP 446).
        # setsid: a process group of its own, so that close() also ends its helper processes.
        log = self._stderr.fileno()
        try:
            self._pid = os.posix_spawn(
                exe,
                args,
                dict(os.environ),
                file_actions=[
                    (os.POSIX_SPAWN_OPEN, 0, os.devnull, os.O_RDONLY, 0),
                    (os.POSIX_SPAWN_DUP2, log, 1),
                    (os.POSIX_SPAWN_DUP2, log, 2),
                    (os.POSIX_SPAWN_DUP2, fd_in, 3),
                    (os.POSIX_SPAWN_DUP2, fd_out, 4),
                ],
                setsid=True,
            )
        except BaseException:
            self.close()
            raise
        finally:
            os.close(fd_in)
            os.close(fd_out)
        try:
            target = self.call("Target.createTarget", {"url": "about:blank"}, browser=True)
            attached = self.call(
                "Target.attachToTarget",
                {"targetId": target["targetId"], "flatten": True},
                browser=True,
            )
            self._session = attached["sessionId"]
            for domain in ("Runtime", "Log", "Page"):
                self.call(f"{domain}.enable")
            self.call(
                "Emulation.setDeviceMetricsOverride",
                {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False},
            )
        except BaseException:
            self.close()
            raise

    # -- transport -------------------------------------------------------------------------

    def _send(self, message: dict[str, Any]) -> None:
        data = json.dumps(message).encode() + b"\0"
        while data:
            try:
                written = os.write(self._to_browser, data)
            except BrokenPipeError as exc:
                raise BrowserError(f"chromium has exited{self._stderr_tail()}") from exc
            data = data[written:]

    def _receive(self, until: float) -> dict[str, Any] | None:
        """The next message from the browser, or None at ``until``; handles events."""
        while b"\0" not in self._buffer:
            left = min(until, self.deadline) - time.monotonic()
            if left <= 0:
                if time.monotonic() >= self.deadline:
                    raise BrowserError("timed out waiting for chromium")
                return None
            ready, _, _ = select.select([self._from_browser], [], [], left)
            if not ready:
                continue
            chunk = os.read(self._from_browser, 1 << 20)
            if not chunk:
                raise BrowserError(f"chromium has exited{self._stderr_tail()}")
            self._buffer += chunk
        raw, self._buffer = self._buffer.split(b"\0", 1)
        message = json.loads(raw)
        if "method" in message:
            self._on_event(message)
        return message

    def _on_event(self, event: dict[str, Any]) -> None:
        self.events.append(event)
        method, params = event["method"], event.get("params", {})
        if method == "Runtime.exceptionThrown":
            details = params["exceptionDetails"]
            exception = details.get("exception") or {}
            description = str(exception.get("description") or "").split("\n", 1)[0]
            text = details.get("text", "Uncaught")
            message = f"{text} {description}".strip() if description else text
            where = _where(
                details.get("url"), details.get("lineNumber"), details.get("columnNumber")
            )
            self.errors.append(message + where)
        elif method == "Runtime.consoleAPICalled" and params.get("type") in ("error", "assert"):
            text = " ".join(_describe_remote(arg) for arg in params.get("args", []))
            if params["type"] == "assert":
                text = f"Assertion failed: {text}".strip()
            frames = (params.get("stackTrace") or {}).get("callFrames") or [{}]
            top = frames[0]
            self.errors.append(
                text + _where(top.get("url"), top.get("lineNumber"), top.get("columnNumber"))
            )
        elif method == "Log.entryAdded" and params["entry"].get("level") == "error":
            entry = params["entry"]
            self.errors.append(entry.get("text", "") + _where(entry.get("url")))

    def call(
        self, method: str, params: dict[str, Any] | None = None, browser: bool = False
    ) -> dict[str, Any]:
        """Send a DevTools command (to the page, or with ``browser`` to the browser) and
        return its result; events that arrive meanwhile are handled."""
        self._next_id += 1
        message: dict[str, Any] = {"id": self._next_id, "method": method, "params": params or {}}
        if not browser:
            message["sessionId"] = self._session
        self._send(message)
        while True:
            reply = self._receive(self.deadline)
            if reply is not None and reply.get("id") == self._next_id:
                if "error" in reply:
                    raise BrowserError(f"{method}: {reply['error'].get('message')}")
                return reply.get("result", {})

    def pump(self, seconds: float) -> None:
        """Handle events for ``seconds`` (console errors that arrive late are collected)."""
        until = time.monotonic() + seconds
        while self._receive(until) is not None:
            pass

    def wait_event(self, method: str, since: int = 0) -> dict[str, Any]:
        """Wait for an event ``method`` (the first from ``self.events[since]`` on, which may
        have arrived already); return its params."""
        while True:
            for event in self.events[since:]:
                if event["method"] == method:
                    return event.get("params", {})
            since = len(self.events)
            self._receive(self.deadline)

    # -- page ------------------------------------------------------------------------------

    def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression in the page (promises awaited).

        A throw here is raised as :class:`BrowserError`, not counted as a console error.
        """
        result = self.call(
            "Runtime.evaluate",
            {"expression": expression, "returnByValue": True, "awaitPromise": True},
        )
        if "exceptionDetails" in result:
            details = result["exceptionDetails"]
            description = (details.get("exception") or {}).get("description")
            raise BrowserError(f"evaluate({expression[:60]!r}): {description or details}")
        return result.get("result", {}).get("value")

    def goto(
        self,
        url: str,
        ready: str = PLOTLY_READY,
        wait_ms: int = 300,
        ready_timeout_s: float = 15,
    ) -> None:
        """Load ``url`` (its ``#fragment`` kept), wait for the load event, then until the
        JavaScript expression ``ready`` is true (by default: every plotly graph has drawn),
        two animation frames, and ``wait_ms`` more (events keep being handled meanwhile).

        Raises :class:`PageNotDrawnError` when ``ready`` is still false ``ready_timeout_s``
        after the load event, or when plotly shows its "WebGL is not supported" notice (the
        browser's WebGL is broken: a flag is missing, not the page's fault).

        A page can be loaded after another: the browser goes to about:blank in between, so
        that a URL that differs only in its fragment is a fresh load too, not a same-document
        jump (which fires no load event). Errors accumulate in :attr:`errors` across loads.
        """
        if self._loaded:
            self._loaded = False
            self.goto("about:blank", ready="true", wait_ms=0)
        since = len(self.events)
        result = self.call("Page.navigate", {"url": url})
        if result.get("errorText"):
            raise BrowserError(f"cannot load {url}: {result['errorText']}")
        self.wait_event("Page.loadEventFired", since)
        until = time.monotonic() + ready_timeout_s
        while not self.evaluate(ready):
            if time.monotonic() > until:
                raise PageNotDrawnError(
                    f"{url} not drawn {ready_timeout_s:g} s after loading ({ready} stayed false)",
                    list(self.errors),
                )
            self.pump(0.05)
        self.evaluate(_TWO_FRAMES)
        self.pump(wait_ms / 1000)
        self._loaded = url != "about:blank"
        if self.evaluate(NO_WEBGL):
            raise PageNotDrawnError(
                "plotly shows 'WebGL is not supported': chromium gave the page no WebGL context"
                " (see CHROMIUM_FLAGS)",
                list(self.errors),
            )

    def screenshot(self) -> np.ndarray:
        """The viewport as an RGB uint8 array of shape (height, width, 3)."""
        result = self.call("Page.captureScreenshot", {"format": "png"})
        png = base64.b64decode(result["data"])
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))

    # -- shutdown --------------------------------------------------------------------------

    def _stderr_tail(self, chars: int = 2000) -> str:
        self._stderr.seek(0)
        text = self._stderr.read().decode(errors="replace")
        return f"; its output ends:\n{text[-chars:]}" if text else ""

    def _exited(self) -> bool:
        """Whether the browser has exited (it stays a zombie until reaped, so that its pid, the
        id of its process group, cannot be reused meanwhile)."""
        assert self._pid is not None
        info = os.waitid(os.P_PID, self._pid, os.WEXITED | os.WNOHANG | os.WNOWAIT)
        return info is not None

    def close(self) -> None:
        """Stop the browser (Browser.close, then SIGKILL to its process group after 5 s; its
        renderer and GPU processes are in that group too) and remove its profile."""
        if self._pid is not None:
            if not self._exited():
                with suppress(BrowserError):
                    self._send({"id": self._next_id + 1, "method": "Browser.close"})
                until = time.monotonic() + 5
                while not self._exited() and time.monotonic() < until:
                    time.sleep(0.05)
            with suppress(ProcessLookupError):
                os.killpg(self._pid, signal.SIGKILL)
            os.waitpid(self._pid, 0)
            self._pid = None
        for fd in (self._to_browser, self._from_browser):
            with suppress(OSError):
                os.close(fd)
        self._stderr.close()
        self._profile.cleanup()


@contextmanager
def open_page(
    url: str,
    size: tuple[int, int] = (1000, 800),
    wait_ms: int = 300,
    timeout_s: float = 60,
    ready: str = PLOTLY_READY,
) -> Iterator[Page]:
    """A headless Chromium showing ``url`` at ``size`` = (width, height) px, loaded and drawn
    (see :meth:`Page.goto`); the browser is stopped on exit."""
    page = Page(size, timeout_s)
    try:
        page.goto(url, ready=ready, wait_ms=wait_ms)
        yield page
    finally:
        page.close()


def console_errors(url: str, timeout_s: float = 60, settle_ms: int = 500) -> list[str]:
    """The console errors and uncaught JavaScript exceptions of the page at ``url``, from the
    start of loading until ``settle_ms`` after it has loaded and its plotly graphs have
    drawn; warnings are not included. Each is one line, with its source where known.

    A page that loads but does not draw (:class:`PageNotDrawnError`) gets the reason as a last
    entry, so that ``assert console_errors(url) == []`` fails with it; a page that cannot be
    loaded at all raises :class:`BrowserError`.
    """
    page = Page((1000, 800), timeout_s)
    try:
        page.goto(url, wait_ms=settle_ms)
    except PageNotDrawnError as exc:
        return [*exc.errors, exc.reason]
    finally:
        page.close()
    return list(page.errors)


def screenshot(
    url: str, size: tuple[int, int] = (1000, 800), wait_ms: int = 300, timeout_s: float = 60
) -> np.ndarray:
    """A screenshot, RGB uint8 of shape (height, width, 3), of the page at ``url`` (a
    ``#fragment`` is kept) in a ``size`` = (width, height) px viewport, taken ``wait_ms``
    after it has loaded and its plotly graphs (WebGL included) have drawn."""
    with open_page(url, size=size, wait_ms=wait_ms, timeout_s=timeout_s) as page:
        return page.screenshot()


def file_url(path: str | os.PathLike[str], fragment: str = "") -> str:
    """The file:// URL of ``path``, with ``#fragment`` when given."""
    url = Path(path).resolve().as_uri()
    return f"{url}#{fragment}" if fragment else url
