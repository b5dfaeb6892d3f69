"""The report's one HTML page: sections of tables, pictures and plotly figures, with plotly's
script embedded once (plotly's offline mode), so the page opens from disk with no network.

The page reads its URL fragment, so a link (or a headless browser) can show one view from a
given angle: ``index.html#view=cameras&camera=cameras:1.5,0.2,0.8`` shows only the figure
``cameras``, its 3D camera's eye at (1.5, 0.2, 0.8) (plotly's scene units).
"""

from __future__ import annotations

import html
import json
from typing import Any

_STYLE = """
body { font-family: system-ui, sans-serif; margin: 0 2em 2em; color: #222; }
h1 { font-size: 1.5em; } h2 { margin-top: 1.6em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 0.5em 0; font-size: 0.9em; }
td, th { border: 1px solid #ddd; padding: 3px 8px; text-align: left; vertical-align: top; }
th { background: #f3f3f3; }
.grid { display: flex; flex-wrap: wrap; gap: 8px; }
.tile { width: 170px; font-size: 0.75em; border: 2px solid #ccc; padding: 3px; }
.tile img { width: 100%; display: block; }
.tile.ok { border-color: #4a4; } .tile.bad { border-color: #c33; background: #fee; }
.depth { width: 360px; } .depth .pair { display: flex; gap: 2px; }
.depth .pair img { width: 50%; }
.state-done { color: #282; } .state-stale { color: #b60; } .state-pending { color: #888; }
.renders img { width: 360px; margin: 2px; border: 1px solid #ddd; }
.muted { color: #777; }
"""

_SCRIPT = """
(function () {
  function parse() {
    var out = {view: null, cameras: {}};
    var hash = decodeURIComponent(window.location.hash.replace(/^#/, ""));
    hash.split("&").forEach(function (part) {
      var kv = part.split("="); if (kv.length !== 2) { return; }
      if (kv[0] === "view") { out.view = kv[1]; }
      if (kv[0] === "camera") {
        var m = kv[1].split(":"); if (m.length !== 2) { return; }
        var e = m[1].split(",").map(Number);
        if (e.length === 3 && e.every(isFinite)) { out.cameras[m[0]] = e; }
      }
    });
    return out;
  }
  function apply() {
    var want = parse();
    document.querySelectorAll("section").forEach(function (s) {
      s.style.display = (!want.view || s.querySelector("#" + CSS.escape(want.view))) ? "" : "none";
    });
    document.body.classList.toggle("single", !!want.view);
    Object.keys(want.cameras).forEach(function (id) {
      var gd = document.getElementById(id); if (!gd || !window.Plotly) { return; }
      var e = want.cameras[id];
      window.Plotly.relayout(gd, {"scene.camera.eye": {x: e[0], y: e[1], z: e[2]}});
    });
  }
  window.addEventListener("load", apply);
  window.addEventListener("hashchange", apply);
})();
"""


def esc(value: Any) -> str:
    return html.escape(str(value))


def table(header: list[str], rows: list[list[Any]], raw: bool = False) -> str:
    """An HTML table; cells are escaped unless ``raw``."""
    cell = (lambda v: str(v)) if raw else esc
    head = "".join(f"<th>{esc(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{cell(v)}</td>" for v in r) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def figure_html(fig: Any, div_id: str) -> str:
    """A plotly figure as a div (plotly's script is in the page's head)."""
    import plotly.io as pio

    return pio.to_html(
        fig,
        include_plotlyjs=False,
        full_html=False,
        div_id=div_id,
        config={"displaylogo": False, "responsive": True},
    )


def page(title: str, sections: list[tuple[str, str]], numbers: dict[str, Any]) -> str:
    """The whole page: ``sections`` are (heading, inner HTML); ``numbers`` (report.json) is
    embedded too, as ``<script type="application/json" id="report-data">``."""
    from plotly.offline import get_plotlyjs

    data = json.dumps(numbers).replace("</", "<\\/")
    body = "".join(f"<section><h2>{esc(h)}</h2>{inner}</section>" for h, inner in sections)
    return (
        "<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>"
        f"<title>{esc(title)}</title><style>{_STYLE}</style>"
        f"<script>{get_plotlyjs()}</script></head><body>"
        f"<h1>{esc(title)}</h1>{body}"
        f"<script type='application/json' id='report-data'>{data}</script>"
        f"<script>{_SCRIPT}</script></body></html>\n"
    )
