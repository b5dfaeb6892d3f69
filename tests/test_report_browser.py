"""The report of a finished sample workspace in a real headless browser (Debian's `chromium`;
skipped, with the reason, where it is absent): it loads from file:// with no network and no
console error, and its two 3D views draw something that turns with the camera set in the URL
fragment (``#view=ID&camera=ID:x,y,z``)."""

from __future__ import annotations

import shutil

import browser
import numpy as np
import pytest

from mvs_cli.workspace import Workspace

pytestmark = pytest.mark.slow

SIZE = (900, 700)


@pytest.fixture(scope="module")
def report_url(small_finished_ws: Workspace, tmp_path_factory) -> str:
    if browser.find_chromium() is None:
        pytest.skip("chromium is not installed (apt-get install chromium)")
    from mvs_cli.report import write_report

    root = tmp_path_factory.mktemp("browser") / "ws"
    shutil.copytree(small_finished_ws.root, root)
    return browser.file_url(write_report(Workspace(root)).index_path)


def test_the_report_loads_offline_without_console_errors(report_url: str):
    assert browser.console_errors(report_url) == []


@pytest.mark.parametrize("view", ["cameras3d", "mesh3d"])
def test_the_3d_views_draw_and_turn_with_the_camera(report_url: str, view: str):
    eye = f"document.getElementById('{view}')._fullLayout.scene.camera.eye"
    with browser.open_page(f"{report_url}#view={view}", size=SIZE) as page:
        first = page.screenshot().astype(int)
        page.goto(f"{report_url}#view={view}&camera={view}:-1.6,0.4,0.9")
        assert page.evaluate(eye) == {"x": -1.6, "y": 0.4, "z": 0.9}
        turned = page.screenshot().astype(int)
        assert page.errors == []
    for shot in (first, turned):
        area = shot[120:-40, 40:-40]
        assert area.std() > 8, "well above a blank page's"
        q = area // 8
        assert np.unique(q[..., 0] * 1024 + q[..., 1] * 32 + q[..., 2]).size > 100
    assert np.abs(first - turned).mean() > 2, "the picture turns with the camera"
