"""tests/browser.py on generated pages: a self-contained plotly report (scatter3d and mesh3d
in WebGL, the camera set from the URL fragment), a page with deliberate errors, a blank page."""

from __future__ import annotations

import os
import re
from pathlib import Path

import browser
import numpy as np
import pytest
from browser import BrowserError, PageNotDrawnError, console_errors, open_page, screenshot

SIZE = (640, 480)  # (width, height) px

# What the report will do: ``index.html#camera=eye:1.5,0.2,0.8`` sets the 3D camera.
CAMERA_FROM_FRAGMENT = """<script>
function cameraFromFragment() {
  const m = location.hash.match(/camera=eye:([-\\d.]+),([-\\d.]+),([-\\d.]+)/);
  if (!m) return;
  const gd = document.querySelector('.js-plotly-plot');
  Plotly.relayout(gd, {'scene.camera': {eye: {x: +m[1], y: +m[2], z: +m[3]}}});
}
window.addEventListener('load', cameraFromFragment);
window.addEventListener('hashchange', cameraFromFragment);
</script>"""

DELIBERATE_ERRORS = """<script>
console.error("y");
console.warn("a warning is not an error");
console.log("nor is a log line");
throw new Error("x");
</script>"""

# One of each kind of error, plus the levels that are not errors.
ERROR_KINDS = """<!DOCTYPE html><html><head>
<script src="https://cdn.example.invalid/plotly.min.js"></script>
</head><body><p>errors</p><script>
console.warn("w"); console.info("i"); console.log("l"); console.debug("d");
console.assert(1 === 2, "one is not two");
console.error("obj", 42);
Promise.reject(new Error("rejected"));
setTimeout(() => { throw new TypeError("late"); }, 100);
</script></body></html>"""


def _without_source(error: str) -> str:
    """An error line less its `` (url:line:column)``."""
    return re.sub(r" \([^()]*\)$", "", error)


def _without_a_browser(test):
    """Marks a test that needs no Chromium: the skip below leaves it to run."""
    test.without_a_browser = True
    return test


def _skip_without_chromium() -> None:
    if browser.find_chromium() is None:
        pytest.skip("chromium is not installed (apt-get install chromium)")


@pytest.fixture(autouse=True)
def _chromium(request: pytest.FixtureRequest) -> None:
    if not getattr(request.function, "without_a_browser", False):
        _skip_without_chromium()


@pytest.fixture(scope="module")
def pages(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """report.html (scatter3d + mesh3d, camera from the fragment), report_errors.html (the same
    with a throw and a console.error), kinds.html (ERROR_KINDS), blank.html."""
    _skip_without_chromium()  # set up before the autouse skip: a module fixture goes first
    go = pytest.importorskip("plotly.graph_objects")
    pio = pytest.importorskip("plotly.io")
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(400, 3))
    verts = rng.uniform(-2, 2, size=(30, 3))
    tri = rng.integers(0, len(verts), size=(40, 3))
    fig = go.Figure(
        [
            go.Scatter3d(
                x=pts[:, 0],
                y=pts[:, 1],
                z=pts[:, 2],
                mode="markers",
                marker={"size": 3, "color": pts[:, 2]},
            ),
            go.Mesh3d(
                x=verts[:, 0],
                y=verts[:, 1],
                z=verts[:, 2],
                i=tri[:, 0],
                j=tri[:, 1],
                k=tri[:, 2],
                color="orange",
                opacity=0.6,
            ),
        ]
    )
    fig.update_layout(margin={"l": 0, "r": 0, "t": 0, "b": 0}, showlegend=False)
    html = pio.to_html(fig, include_plotlyjs=True, full_html=True, config={"displayModeBar": False})
    assert "<script src=" not in html, "plotly's script is embedded"
    root = tmp_path_factory.mktemp("pages")
    out = {
        "report": html.replace("</body>", CAMERA_FROM_FRAGMENT + "</body>"),
        "report_errors": html.replace("</body>", DELIBERATE_ERRORS + "</body>"),
        "kinds": ERROR_KINDS,
        "blank": "<!DOCTYPE html><html><body style='background:#fff'></body></html>",
    }
    paths = {}
    for name, text in out.items():
        paths[name] = root / f"{name}.html"
        paths[name].write_text(text, encoding="utf-8")
    return paths


@_without_a_browser
def test_find_chromium_gives_the_first_executable_on_the_path(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Fake browsers on a PATH of their own: a file that is not executable is passed over,
    the names are tried in their order (chromium, chromium-browser, google-chrome), and
    without any the answer is None."""
    first, second, empty = tmp_path / "first", tmp_path / "second", tmp_path / "empty"
    for folder in (first, second, empty):
        folder.mkdir()

    def fake(path: Path, executable: bool = True) -> Path:
        path.write_text("#!/bin/sh\nexit 0\n")
        path.chmod(0o755 if executable else 0o644)
        return path

    fake(first / "chromium", executable=False)
    chrome = fake(first / "google-chrome")
    chromium_browser = fake(second / "chromium-browser")
    monkeypatch.setenv("PATH", f"{first}{os.pathsep}{second}")
    path = browser.find_chromium()
    assert path == str(chromium_browser) and os.access(path, os.X_OK)
    chromium_browser.unlink()
    assert browser.find_chromium() == str(chrome)
    monkeypatch.setenv("PATH", str(empty))
    assert browser.find_chromium() is None


def test_plotly_report_has_no_console_errors(pages: dict[str, Path]) -> None:
    assert console_errors(pages["report"].as_uri()) == []


def test_throw_and_console_error_are_caught_warnings_are_not(pages: dict[str, Path]) -> None:
    errors = console_errors(pages["report_errors"].as_uri())
    assert [_without_source(e) for e in errors] == ["y", "Uncaught Error: x"], errors
    assert all(str(pages["report_errors"]) in e for e in errors), "each names its source"


def test_every_kind_of_error_is_caught(pages: dict[str, Path]) -> None:
    errors = [_without_source(e) for e in console_errors(pages["kinds"].as_uri())]
    # the network is unreachable by design: a page that is not self-contained shows it
    assert errors == [
        "Failed to load resource: net::ERR_NAME_NOT_RESOLVED",
        "Assertion failed: one is not two",
        "obj 42",
        "Uncaught (in promise) Error: rejected",
        "Uncaught TypeError: late",
    ]


def test_a_missing_file_raises(tmp_path: Path) -> None:
    with pytest.raises(BrowserError, match="ERR_FILE_NOT_FOUND"):
        console_errors((tmp_path / "absent.html").as_uri(), timeout_s=20)


def test_screenshot_shows_the_webgl_plot(pages: dict[str, Path]) -> None:
    blank = screenshot(pages["blank"].as_uri(), size=SIZE)
    assert blank.shape == (SIZE[1], SIZE[0], 3) and blank.dtype == np.uint8
    assert blank.std() < 1
    with open_page(pages["report"].as_uri(), size=SIZE) as page:
        renderer = page.evaluate(
            "(() => { const gl = document.createElement('canvas').getContext('webgl');"
            " const i = gl.getExtension('WEBGL_debug_renderer_info');"
            " return gl.getParameter(i.UNMASKED_RENDERER_WEBGL); })()"
        )
        rgb = page.screenshot()
    assert "SwiftShader" in renderer
    plot = rgb[40:-40, 40:-40].astype(int)
    assert plot.std() > 8, "well above a blank page's"
    # plotly's grey "WebGL is not supported" notice has about 45 colours; the drawn plot 400+
    q = plot // 8
    colours = np.unique(q[..., 0] * 1024 + q[..., 1] * 32 + q[..., 2]).size
    assert colours > 150, colours
    orange = (plot[..., 0] > 200) & (plot[..., 1] > 100) & (plot[..., 2] < 120)
    assert orange.mean() > 0.005, "the mesh3d is drawn"


def test_camera_from_the_url_fragment_changes_the_picture(pages: dict[str, Path]) -> None:
    url = pages["report"].as_uri()
    eye = "document.querySelector('.js-plotly-plot')._fullLayout.scene.camera.eye"
    with open_page(url + "#camera=eye:1.5,0.2,0.8", size=SIZE) as page:
        assert page.evaluate(eye) == {"x": 1.5, "y": 0.2, "z": 0.8}
        moved = page.screenshot().astype(int)
        page.goto(url)  # a fresh load, not a same-document jump
        assert page.evaluate(eye) == {"x": 1.25, "y": 1.25, "z": 1.25}, "plotly's default"
        default = page.screenshot().astype(int)
    assert np.abs(moved - default).mean() > 2


def test_no_webgl_is_reported_not_passed(
    pages: dict[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    """With WebGL off, plotly draws its notice and logs nothing: the helpers must say so."""
    monkeypatch.setattr(browser, "CHROMIUM_FLAGS", (*browser.CHROMIUM_FLAGS, "--disable-webgl"))
    errors = console_errors(pages["report"].as_uri())
    assert len(errors) == 1 and "WebGL is not supported" in errors[0], errors
    with pytest.raises(PageNotDrawnError, match="WebGL"):
        screenshot(pages["report"].as_uri(), size=SIZE)
