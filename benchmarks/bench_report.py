"""The report page of a 50-view scene, a rerun with nothing changed, and a run killed during the
depth stage then run again: the targets of the report issue.

The scene: the sample generator's default scene ``still_life`` with its rig's ``num_views`` set
to 50 (640x480), written by the public ``mvs_cli.sample.write_scene`` while the name
``get_scene`` that ``mvs_cli.sample.writer`` looks the scene up by is patched, in this process
only, to return that 50-view spec (the package is not changed; no private function is used).
Every ``mvs`` command runs as a subprocess with the ``fast`` preset and one option more,
``--undistort-max-image-size-px 480`` (:data:`EXTRA`): depth maps at 480x360 instead of the
preset's 640x480, so that the whole benchmark stays under about 15 minutes on 2 cores (at
640x480 it took 17 minutes there, the first run 9, with other work on the same cores). Times
are taken from outside (wall seconds, Python's start-up included).

1. ``mvs run IMAGES WS --preset fast`` (the first run, timed); the page ``WS/report/index.html``
   and ``report.json``: their size, the registered views, the ``<img>`` tags and plotly divs of
   the page, and what takes its room: plotly's script (``len(plotly.offline.get_plotlyjs())``),
   the inline JPEG data URIs, the embedded report.json (``<script id='report-data'>``) and the
   rest (the figures' data and the markup); then ``mvs report WS --force`` (timed; its own
   time as it prints it too).
2. ``mvs run IMAGES WS --preset fast`` again, nothing changed: its wall time against the first.
3. In a fresh workspace, ``mvs run`` in its own process group, polled until ``WS/depth_raw``
   holds at least a third of the views' raw maps while ``WS/depth`` holds none (so the kill
   lands in PatchMatch, pass 1 of the depth stage); the whole group is SIGKILLed, and the raw
   maps left are counted once every process of the group is gone. Then the same command again
   (``--json``): the depth stage's ``computed`` (its summary) and ``filtered`` (its record in
   ``WS/workspace.json``), a depth map for every view, a mesh, and ``mvs info WS --json``.

Targets: the page < 20 MB; the rerun < 5 % of the first run's time; the resumed run computes
exactly the views without a raw map at the kill (computed == views - raw maps) and ends with
a depth map for every view, a mesh, and every stage done. Exit 1 when one fails.

Writes the section ``## Report and reruns`` of ``BENCHMARKS.md``.

Usage: python benchmarks/bench_report.py [--out BENCHMARKS.md] [--keep DIR]
    (with --keep, a scene already written in DIR/scene is reused; the workspaces are redone)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any
from unittest import mock

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness as bh  # noqa: E402  (the benchmarks' harness: paths, timing, tables, sections)

SECTION_TITLE = "## Report and reruns"
SCENE = "still_life"
NUM_VIEWS = 50
PRESET = "fast"
EXTRA = ["--undistort-max-image-size-px", "480"]  # depth maps at 480x360 (see the docstring)
PAGE_MAX_MB = 20.0
RERUN_MAX_RATIO = 0.05
KILL_FRACTION = 1 / 3
POLL_S = 0.1


def log(msg: str) -> None:
    print(f"{time.strftime('%H:%M:%S')} bench_report: {msg}", flush=True)


def make_scene(out_dir: Path) -> tuple[Path, float, bool]:
    """The 50-view still_life in ``out_dir``: (image folder, seconds, reused)."""
    from mvs_cli.sample import scenes, writer

    spec = scenes.get_scene(SCENE)
    spec = dataclasses.replace(spec, rig=dataclasses.replace(spec.rig, num_views=NUM_VIEWS))
    with mock.patch.object(writer, "get_scene", lambda name: spec):
        s = writer.write_scene(SCENE, out_dir)
    return out_dir / "images", s.wall_time_s, s.reused


def mvs(args: list[str], log_file: Path) -> tuple[bh.CommandRun, float]:
    """``mvs ARGS`` as a subprocess: (result, wall seconds); stderr goes to ``log_file``."""
    r = bh.run_mvs(args, log_file)
    if r.returncode != 0:
        raise SystemExit(f"mvs {' '.join(args)} failed ({r.returncode}); see {log_file}")
    return r, r.wall_s


def run_cmd(images: Path, ws: Path) -> list[str]:
    return ["run", str(images), str(ws), "--preset", PRESET, "--json", *EXTRA]


def stage(summary: dict[str, Any], name: str) -> dict[str, Any]:
    return next(s for s in summary["stages"] if s["stage"] == name)


def npz_files(folder: Path) -> list[Path]:
    """The finished maps below ``folder`` (image names may hold folders; atomic writes'
    temporaries start with a dot)."""
    if not folder.is_dir():
        return []
    return [p for p in folder.rglob("*.npz") if not p.name.startswith(".")]


def page_breakdown(index: Path) -> dict[str, Any]:
    from plotly.offline import get_plotlyjs

    text = index.read_text(encoding="utf-8")
    total = len(text.encode())
    plotly_js = len(get_plotlyjs().encode())
    jpegs = [m.group(0) for m in re.finditer(r"data:image/jpeg;base64,[A-Za-z0-9+/=]+", text)]
    m = re.search(r"<script type='application/json' id='report-data'>(.*?)</script>", text, re.S)
    numbers = len(m.group(1).encode()) if m else 0
    jpeg = sum(len(u) for u in jpegs)
    return {
        "total": total,
        "plotly_js": plotly_js,
        "jpeg": jpeg,
        "jpeg_count": len(jpegs),
        "numbers": numbers,
        "rest": total - plotly_js - jpeg - numbers,
        "img_tags": len(re.findall(r"<img\b", text)),
        "plotly_divs": text.count('class="plotly-graph-div"'),
        "figure_ids": re.findall(r'<div id="([^"]+)" class="plotly-graph-div"', text),
    }


def group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def kill_during_depth(images: Path, ws: Path, views: int, log_file: Path) -> dict[str, Any]:
    """Start ``mvs run`` in its own group; SIGKILL the group in PatchMatch (see the docstring)."""
    want = math.ceil(views * KILL_FRACTION)
    with log_file.open("a") as err:
        proc = subprocess.Popen(
            [str(bh.MVS), *run_cmd(images, ws)],
            stdout=subprocess.DEVNULL,
            stderr=err,
            start_new_session=True,
        )
    t0 = time.perf_counter()
    seen = 0
    try:
        while proc.poll() is None:
            seen = len(npz_files(ws / "depth_raw"))
            if seen >= want and not npz_files(ws / "depth"):
                os.killpg(proc.pid, signal.SIGKILL)
                break
            time.sleep(POLL_S)
        else:
            raise SystemExit(
                f"the run ended ({proc.returncode}) before the kill: {seen} raw maps seen"
            )
    finally:
        if proc.poll() is None and group_alive(proc.pid):
            os.killpg(proc.pid, signal.SIGKILL)
    killed_after = time.perf_counter() - t0
    proc.wait()
    deadline = time.monotonic() + 30
    while group_alive(proc.pid) and time.monotonic() < deadline:  # the workers too
        time.sleep(0.05)
    raw_dir = ws / "depth_raw"
    temporaries = (
        [p for p in raw_dir.rglob("*") if p.is_file() and p.name.startswith(".")]
        if raw_dir.is_dir()
        else []
    )
    return {
        "wanted": want,
        "seen_at_poll": seen,
        "raw_at_kill": len(npz_files(raw_dir)),
        "filtered_at_kill": len(npz_files(ws / "depth")),
        "temporaries": len(temporaries),
        "killed_after_s": killed_after,
        "group_gone": not group_alive(proc.pid),
    }


def info_states(ws: Path, log_file: Path) -> dict[str, str]:
    r, _ = mvs(["info", str(ws), "--json"], log_file)
    return {s["stage"]: s["state"] for s in json.loads(r.stdout)["stages"]}


def mb(n: float) -> str:
    return f"{n / 1e6:.2f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    bh.add_common_arguments(ap, keep_help="keep the scene and workspaces in this folder")
    args = ap.parse_args()
    t_start = time.perf_counter()
    with bh.work_folder(args.keep, "bench-report-") as root:
        ws1, ws2 = root / "ws", root / "ws_killed"
        for ws in (ws1, ws2):
            shutil.rmtree(ws, ignore_errors=True)
        logs = root / "logs"
        logs.mkdir(exist_ok=True)
        log(f"machine: {bh.machine_info()}; work in {root}")
        images, scene_s, reused = make_scene(root / "scene")
        log(f"scene: {NUM_VIEWS} views in {images} ({'reused' if reused else f'{scene_s:.0f} s'})")

        # 1. the first run and its page
        r, first_s = mvs(run_cmd(images, ws1), logs / "first_run.log")
        first = json.loads(r.stdout)
        sfm, depth1 = stage(first, "sfm")["counts"], stage(first, "depth")["counts"]
        views = int(depth1["views"])
        index, numbers_json = ws1 / "report" / "index.html", ws1 / "report" / "report.json"
        page_mb = index.stat().st_size / 1e6
        json_mb = numbers_json.stat().st_size / 1e6
        und = json.loads((ws1 / "workspace.json").read_text())["stages"]["undistort"]["counts"]
        first_stage_s = {s["stage"]: s["wall_time_s"] for s in first["stages"]}
        log(f"first run {first_s:.1f} s; page {page_mb:.2f} MB; {views} depth views")
        r, report_s = mvs(["report", str(ws1), "--force"], logs / "report.log")
        m = re.search(r"\(([\d.]+) s, ([\d.]+) MB\)", r.stdout)
        report_own_s = float(m.group(1)) if m else float("nan")
        parts = page_breakdown(index)
        log(f"report --force {report_s:.1f} s (its own {report_own_s:.1f} s); {parts}")

        # 2. a rerun with nothing changed
        r, rerun_s = mvs(run_cmd(images, ws1), logs / "rerun.log")
        rerun = json.loads(r.stdout)
        rerun_ran = [s["stage"] for s in rerun["stages"] if s["ran"]]
        states1 = info_states(ws1, logs / "info.log")
        log(f"rerun {rerun_s:.2f} s ({rerun_s / first_s:.3%}); stages that ran: {rerun_ran}")

        # 3. killed during the depth stage, then run again
        kill = kill_during_depth(images, ws2, views, logs / "killed_run.log")
        log(f"killed: {kill}")
        r, resume_s = mvs(run_cmd(images, ws2), logs / "resumed_run.log")
        resumed = json.loads(r.stdout)
        resumed_ran = [s["stage"] for s in resumed["stages"] if s["ran"]]
        computed = int(stage(resumed, "depth")["counts"]["computed"])
        manifest = json.loads((ws2 / "workspace.json").read_text())
        depth_counts = manifest["stages"]["depth"]["counts"]
        filtered = int(depth_counts["filtered"])
        views2 = int(depth_counts["views"])
        maps = len(npz_files(ws2 / "depth"))
        mesh_ok = (ws2 / "mesh" / "mesh.ply").is_file()
        states2 = info_states(ws2, logs / "info.log")
        log(
            f"resumed {resume_s:.1f} s: computed {computed}, filtered {filtered}, "
            f"{maps} maps of {views2}, mesh {mesh_ok}, stages that ran {resumed_ran}, {states2}"
        )
    total_min = (time.perf_counter() - t_start) / 60

    # ---- verdicts
    page_ok = page_mb < PAGE_MAX_MB
    ratio = rerun_s / first_s
    rerun_ok = ratio < RERUN_MAX_RATIO
    expected = views2 - kill["raw_at_kill"]
    all_done1 = all(s == "done" for s in states1.values())
    all_done2 = all(s == "done" for s in states2.values())
    resume_ok = (
        computed == expected
        and kill["filtered_at_kill"] == 0
        and maps == views2
        and mesh_ok
        and all_done2
    )
    not_done2 = [k for k, v in states2.items() if v != "done"]
    targets = [
        [
            f"page < {PAGE_MAX_MB:.0f} MB",
            f"{page_mb:.2f} MB ({page_mb / PAGE_MAX_MB:.2f} of the limit)",
            bh.verdict(page_ok),
        ],
        [
            f"rerun, nothing changed, < {RERUN_MAX_RATIO:.0%} of the first run",
            f"{rerun_s:.2f} / {first_s:.1f} s = {ratio:.2%} ({len(rerun_ran)} stages ran; "
            f"`mvs info`: {'all done' if all_done1 else states1})",
            bh.verdict(rerun_ok),
        ],
        [
            "killed in depth, rerun: computes exactly the unfinished views; every map, "
            "a mesh, every stage done",
            f"computed {computed} = {views2} views - {kill['raw_at_kill']} raw maps at the kill"
            f"{'' if computed == expected else f' (expected {expected})'}; {maps}/{views2} "
            f"maps, mesh {'yes' if mesh_ok else 'no'}, `mvs info`: "
            f"{'all done' if all_done2 else 'not done: ' + ', '.join(not_done2)}",
            bh.verdict(resume_ok),
        ],
    ]

    # ---- the section
    t = parts["total"]
    breakdown = [
        [
            "plotly's script (`len(plotly.offline.get_plotlyjs())`)",
            mb(parts["plotly_js"]),
            f"{parts['plotly_js'] / t:.0%}",
        ],
        [
            f"inline JPEG data URIs ({parts['jpeg_count']}: image grid, depth thumbnails "
            "with their images, mesh renders)",
            mb(parts["jpeg"]),
            f"{parts['jpeg'] / t:.0%}",
        ],
        [
            "embedded report.json (`#report-data`)",
            mb(parts["numbers"]),
            f"{parts['numbers'] / t:.0%}",
        ],
        [
            f"the rest: figure data of {parts['plotly_divs']} plotly divs "
            f"({', '.join(parts['figure_ids'])}) and markup",
            mb(parts["rest"]),
            f"{parts['rest'] / t:.0%}",
        ],
        ["**the page**", mb(t), "100%"],
    ]
    measured = [
        [
            "views rendered / registered / with a depth map",
            f"{NUM_VIEWS} / {sfm['registered_images']} / {views}",
        ],
        ["first run (`mvs run IMAGES WS --preset fast`), wall", f"{first_s:.1f} s"],
        [
            "of which the stages",
            ", ".join(f"{k} {v:.1f}" for k, v in first_stage_s.items()) + " s",
        ],
        ["`WS/report/index.html`", f"{page_mb:.2f} MB"],
        ["`WS/report/report.json`", f"{json_mb:.2f} MB"],
        [
            "`mvs report WS --force`, wall (its own time)",
            f"{report_s:.1f} s ({report_own_s:.1f} s)",
        ],
        ["`<img>` tags / plotly divs in the page", f"{parts['img_tags']} / {parts['plotly_divs']}"],
        ["rerun, nothing changed, wall", f"{rerun_s:.2f} s = {ratio:.2%} of the first run"],
        [
            "killed run: raw maps at the kill (of views) / filtered maps / temporaries left",
            f"{kill['raw_at_kill']} of {views2} (kill after {kill['killed_after_s']:.0f} s, "
            f"at >= {kill['wanted']} seen) / {kill['filtered_at_kill']} / {kill['temporaries']}",
        ],
        [
            "run after the kill, wall; depth `computed` / `filtered`",
            f"{resume_s:.1f} s ({resume_s / first_s:.2f} of the first run); "
            f"{computed} / {filtered}",
        ],
        ["stages that ran after the kill", ", ".join(resumed_ran)],
    ]
    options = f"`{' '.join(EXTRA)}`" if EXTRA else "no other option"
    depth_size = f"{und['max_width_px']}x{und['max_height_px']}"
    section = "\n".join(
        [
            SECTION_TITLE,
            "",
            "`python benchmarks/bench_report.py` — the sample scene `still_life` with "
            f"{NUM_VIEWS} views (640x480) instead of 20, `mvs run IMAGES WS --preset {PRESET}` "
            f"({options}: depth maps at {depth_size} instead of the preset's 640x480, so that "
            "the benchmark stays under about 15 minutes) as a subprocess: the first run and "
            "its page "
            "`WS/report/index.html`, `mvs report WS --force`, a rerun with nothing changed, "
            "and, in a fresh workspace, a run SIGKILLed (its whole process group) during "
            f"PatchMatch, once `WS/depth_raw` held a third of the views' raw maps and "
            "`WS/depth` none, then run again. Times are wall seconds from outside (Python's "
            "start-up included) on a shared 2-core machine, measured in the same run; ratios "
            "are of times of that run.",
            "",
            f"Machine: {bh.machine_info()}. Total benchmark time {total_min:.1f} min.",
            "",
            bh.md_table(["measured", "value"], measured),
            "",
            "What takes the page's room:",
            "",
            bh.md_table(["part", "MB", "share"], breakdown),
            "",
            "Targets:",
            "",
            bh.md_table(["target", "measured", "result"], targets),
            "",
        ]
    )
    print()
    print(bh.text_table(["target", "measured", "result"], targets))
    bh.write_section(args.out, section, SECTION_TITLE)
    return 0 if page_ok and rerun_ok and resume_ok else 1


if __name__ == "__main__":
    sys.exit(main())
