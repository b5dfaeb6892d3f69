"""Scaling: time and peak memory of every stage against the number of photos and their size.

Protocol: the sample scene ``still_life`` rendered from N views on its ring (``mvs sample
still_life DIR --views N --size WxH``; rendering is not timed), then ``mvs run DIR/images WS
--preset P`` as a subprocess, for each preset of ``--presets``, each size of ``--sizes`` and
each N of ``--views``. Per stage, from the workspace's manifest: wall seconds and the stage's
peak resident memory (its process and the children it waited on, as each record keeps it);
the images registered; the strategy ``mvs match`` chose. Per stage and series (preset, size):
the exponent of its time in N (least squares of log time on log N; 1 is linear) and the time
per view and peak memory at the largest N over those at the smallest. ``--out-plot`` draws the
seconds per stage against N (log-log), one panel per series, as a PNG.

Target (issue 27): with the fast preset at 1600x1200, 96 views take at most 1.25 x the time per
view of 24, at most 1.5 x their peak memory, with 96/96 registered.

Writes the section ``## Scaling with the number of photos`` of ``BENCHMARKS.md``.

Usage: python benchmarks/bench_scale.py [--views 24,96] [--sizes 1600x1200] [--presets fast]
       [--out BENCHMARKS.md] [--out-plot benchmarks/scale.png] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness as bh  # noqa: E402

SECTION_TITLE = "## Scaling with the number of photos"
MAX_TIME_RATIO = 1.25
MAX_MEMORY_RATIO = 1.5
log = logging.getLogger("bench_scale")


@dataclass
class Run:
    preset: str
    size: str
    views: int
    wall_s: float
    returncode: int
    stages: dict[str, tuple[float, float]] = field(default_factory=dict)  # wall s, peak MiB
    registered: int = 0
    strategy: str = ""
    peak_mb: float | None = None  # the `mvs run` process's own high-water mark


def measure(preset: str, size: tuple[int, int], n: int, work: Path) -> Run:
    from mvs_cli.sample import write_scene

    tag = f"{preset}_{size[0]}x{size[1]}_{n}"
    scene = work / f"scene_{size[0]}x{size[1]}_{n}"
    write_scene("still_life", scene, num_views=n, size_px=size)
    ws = work / f"ws_{tag}"
    r = bh.run_mvs(["run", scene / "images", ws, "--preset", preset], work / f"{tag}.log")
    run = Run(preset, f"{size[0]}x{size[1]}", n, r.wall_s, r.returncode, peak_mb=r.peak_mb)
    manifest = json.loads((ws / "workspace.json").read_text())
    for name, entry in manifest.get("stages", {}).items():
        if isinstance(entry, dict) and entry.get("status") == "done":
            run.stages[name] = (float(entry.get("wall_time_s", 0.0)),
                                float(entry.get("peak_memory_mb", 0.0)))  # fmt: skip
            if name == "sfm":
                run.registered = int(entry.get("counts", {}).get("registered_images", 0))
            if name == "match":
                run.strategy = str(entry.get("details", {}).get("strategy", ""))
    log.info("%s: %.0f s, rc %d, %d registered", tag, r.wall_s, r.returncode, run.registered)
    return run


def exponent(ns: list[int], ts: list[float]) -> float:
    """The slope of log t on log n (least squares); nan for fewer than two points."""
    ok = [(n, t) for n, t in zip(ns, ts, strict=True) if t > 0]
    if len(ok) < 2:
        return float("nan")
    x, y = np.log([n for n, _ in ok]), np.log([t for _, t in ok])
    return float(np.polyfit(x, y, 1)[0])


def series(runs: list[Run]) -> dict[tuple[str, str], list[Run]]:
    out: dict[tuple[str, str], list[Run]] = {}
    for r in runs:
        out.setdefault((r.preset, r.size), []).append(r)
    return {k: sorted(v, key=lambda r: r.views) for k, v in out.items()}


def stage_order(runs: list[Run]) -> list[str]:
    from mvs_cli.pipeline.runner import STAGE_NAMES

    seen = {s for r in runs for s in r.stages}
    return [s for s in STAGE_NAMES if s in seen]


def run_rows(runs: list[Run], stages: list[str]) -> list[list[str]]:
    rows = []
    for r in runs:
        cells = [r.preset, r.size, str(r.views), f"{r.registered}/{r.views}", r.strategy]
        for s in stages:
            w, m = r.stages.get(s, (float("nan"), float("nan")))
            cells.append(f"{w:.1f} / {m:.0f}" if not math.isnan(w) else bh.MISSING)
        total = sum(w for w, _ in r.stages.values())
        peak = max((m for _, m in r.stages.values()), default=float("nan"))
        cells += [f"{total:.0f}", f"{total / r.views:.2f}", f"{peak:.0f}"]
        rows.append(cells)
    return rows


def scaling_rows(runs: list[Run], stages: list[str]) -> list[list[str]]:
    rows = []
    for (preset, size), rs in series(runs).items():
        if len(rs) < 2:
            continue
        a, b = rs[0], rs[-1]
        for s in [*stages, "total"]:
            if s == "total":
                ta = sum(w for w, _ in a.stages.values())
                tb = sum(w for w, _ in b.stages.values())
                ma = max(m for _, m in a.stages.values())
                mb = max(m for _, m in b.stages.values())
                ts = [sum(w for w, _ in r.stages.values()) for r in rs]
            else:
                ta, ma = a.stages.get(s, (float("nan"),) * 2)
                tb, mb = b.stages.get(s, (float("nan"),) * 2)
                ts = [r.stages.get(s, (0.0, 0.0))[0] for r in rs]
            per_view = (tb / b.views) / (ta / a.views) if ta > 0 else float("nan")
            rows.append(
                [
                    preset, size, s, f"{a.views} -> {b.views}",
                    bh.num(exponent([r.views for r in rs], ts), 2),
                    bh.num(per_view, 2), bh.num(mb / ma if ma > 0 else float("nan"), 2),
                ]
            )  # fmt: skip
    return rows


def verdicts(runs: list[Run]) -> list[tuple[str, str, bool]]:
    out = []
    for (preset, size), rs in series(runs).items():
        if preset != "fast" or size != "1600x1200" or len(rs) < 2:
            continue
        a, b = rs[0], rs[-1]
        ta, tb = (sum(w for w, _ in r.stages.values()) for r in (a, b))
        ma, mb = (max(m for _, m in r.stages.values()) for r in (a, b))
        ratio = (tb / b.views) / (ta / a.views)
        out.append((f"fast 1600x1200: time per view {b.views} vs {a.views} views "
                    f"<= {MAX_TIME_RATIO}", f"{ratio:.2f}", ratio <= MAX_TIME_RATIO))  # fmt: skip
        mem = mb / ma
        out.append((f"fast 1600x1200: peak memory {b.views} vs {a.views} views <= "
                    f"{MAX_MEMORY_RATIO}", f"{mem:.2f}", mem <= MAX_MEMORY_RATIO))  # fmt: skip
        out.append((f"fast 1600x1200: {b.views} views all registered",
                    f"{b.registered}/{b.views}", b.registered == b.views))  # fmt: skip
    return out


def plot(runs: list[Run], stages: list[str], path: Path) -> None:
    """Seconds per stage against N, log-log, one panel per series (PIL: no plotting library
    is a dependency)."""
    from PIL import Image, ImageDraw

    groups = list(series(runs).items())
    w, h, pad = 520, 380, 56
    image = Image.new("RGB", (w * max(1, len(groups)), h), "white")
    draw = ImageDraw.Draw(image)
    colours = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
               "#7f7f7f", "#bcbd22", "#17becf"]  # fmt: skip
    for g, ((preset, size), rs) in enumerate(groups):
        x0 = g * w
        ns = [r.views for r in rs]
        ts = [t for r in rs for t, _ in r.stages.values() if t > 0]
        if not ts:
            continue
        lx = (math.log(min(ns)) - 0.1, math.log(max(ns)) + 0.1)
        ly = (math.log(min(ts)) - 0.2, math.log(max(ts)) + 0.2)

        def at(n: float, t: float) -> tuple[float, float]:
            px = x0 + pad + (math.log(n) - lx[0]) / (lx[1] - lx[0]) * (w - 2 * pad)  # noqa: B023
            py = h - pad - (math.log(t) - ly[0]) / (ly[1] - ly[0]) * (h - 2 * pad)  # noqa: B023
            return px, py

        draw.rectangle([x0 + pad, pad, x0 + w - pad, h - pad], outline="black")
        draw.text((x0 + pad, 12), f"{preset}, {size}: seconds per stage vs views", fill="black")
        for n in ns:
            px, _ = at(n, math.exp(ly[0]))
            draw.text((px - 8, h - pad + 6), str(n), fill="black")
        for t in (0.1, 1, 10, 100, 1000, 10000):
            if ly[0] <= math.log(t) <= ly[1]:
                _, py = at(min(ns), t)
                draw.text((x0 + 8, py - 6), f"{t:g} s", fill="black")
        for k, s in enumerate(stages):
            pts = [at(r.views, r.stages[s][0]) for r in rs if r.stages.get(s, (0, 0))[0] > 0]
            c = colours[k % len(colours)]
            if len(pts) > 1:
                draw.line(pts, fill=c, width=2)
            for px, py in pts:
                draw.ellipse([px - 3, py - 3, px + 3, py + 3], fill=c)
            draw.text((x0 + w - pad + 4 - 52, pad + 4 + 12 * k), s, fill=c)
    path.parent.mkdir(parents=True, exist_ok=True)
    image.save(path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("--views", default="24,96")
    p.add_argument("--sizes", default="1600x1200")
    p.add_argument("--presets", default="fast")
    p.add_argument("--out", type=Path, default=Path("BENCHMARKS.md"))
    p.add_argument("--out-plot", type=Path, default=Path("benchmarks/scale.png"))
    p.add_argument("--keep", type=Path, default=None)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    t_start = time.strftime("%Y-%m-%d %H:%M")
    runs: list[Run] = []
    notes: list[str] = []
    with bh.work_folder(args.keep, "bench-scale-") as work:
        for preset in args.presets.split(","):
            for size_s in args.sizes.split(","):
                size = tuple(int(x) for x in size_s.lower().split("x"))
                for n in (int(v) for v in args.views.split(",")):
                    try:
                        r = measure(preset, size, n, work)  # type: ignore[arg-type]
                    except Exception as e:  # one failure is reported; the run goes on
                        notes.append(f"{preset} {size_s} {n} views: {type(e).__name__}: {e}")
                        log.exception("%s %s %d failed", preset, size_s, n)
                        continue
                    if r.returncode != 0:
                        notes.append(f"{preset} {size_s} {n} views: `mvs run` exit {r.returncode}")
                    runs.append(r)
    stages = stage_order(runs)
    t1 = bh.table(
        ["preset", "size", "views", "registered", "match strategy",
         *[f"{s} s / MiB" for s in stages], "total s", "s per view", "peak MiB"],
        run_rows(runs, stages),
    )  # fmt: skip
    t2 = bh.table(
        ["preset", "size", "stage", "views", "exponent of time in N",
         "time per view, largest / smallest N", "peak memory, largest / smallest N"],
        scaling_rows(runs, stages),
    )  # fmt: skip
    if runs:
        plot(runs, stages, args.out_plot)
    lines = [
        SECTION_TITLE,
        "",
        f"`make bench-scale` ({Path(__file__).name}), {t_start}, {bh.machine_info()}.",
        "",
        (__doc__ or "").split("\n\n")[1].replace("\n", " "),
        "",
        t1,
        "",
        t2,
        "",
        *bh.targets_block(bh.target_rows(verdicts(runs)), echo=True),
        "",
        *(f"- {n}" for n in notes),
        f"Plot: `{args.out_plot}`." if runs else "",
    ]
    print(t1, t2, sep="\n\n")
    bh.write_section(args.out, "\n".join(lines) + "\n", SECTION_TITLE)
    return 0 if all(ok for _, _, ok in verdicts(runs)) else 1


if __name__ == "__main__":
    sys.exit(main())
