"""Memory and time of decoding large PNGs to the feature extractor's size.

``mvs_cli.images.load_image`` (band-by-band PNG decoding straight into the reduced size) against
decoding the whole image with OpenCV and then downscaling it (what it did before), each in a
fresh process, on: a 19000 x 19000 PNG of 1 MB (the decompression bomb of the robustness issue;
over the default pixel limit, so it is given a higher one here), gray and RGB, and an
8000 x 6000 RGB photo-like PNG. Peak memory is the process's maximum resident set during the
decode, read in the process (``mvs_cli.memory.peak_memory``: VmHWM, reset when the decode
starts), minus what it held before the decode (the imports and, for ours, numba's compiled
kernel, loaded on a tiny PNG first).

Writes the section ``## Image decoding`` of ``BENCHMARKS.md``.

Usage: python benchmarks/bench_decode.py [--out BENCHMARKS.md] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness as bh  # noqa: E402  (the benchmarks' harness: paths, timing, tables, sections)

SECTION_TITLE = "## Image decoding"
TARGET_PX = 2000  # features.max_image_size_px of the default preset

CHILD = r"""
import json, sys, time
from pathlib import Path
import cv2
import numpy as np
from mvs_cli.images import _probe, load_image, processing_size
from mvs_cli.memory import peak_memory  # VmHWM (ru_maxrss would carry the parent's over exec)

path, how, gray, tiny = Path(sys.argv[1]), sys.argv[2], sys.argv[3] == "gray", Path(sys.argv[4])
target = int(sys.argv[5])
if how == "ours":
    from mvs_cli import images
    images._STREAM_MIN_PIXELS = 0  # so that the tiny PNG goes through the band reader too
    load_image(_probe(tiny, tiny.name, 10**10), 16, gray=gray)  # numba's kernel, once
with peak_memory() as before:  # an empty block: what the process holds now
    pass
with peak_memory() as during:
    t0 = time.perf_counter()
    info = _probe(path, path.name, 10**10)
    if how == "ours":
        out = load_image(info, target, gray=gray)
    else:
        flags = cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR
        whole = cv2.imread(str(path), flags | cv2.IMREAD_IGNORE_ORIENTATION)
        size = processing_size(info.width_px, info.height_px, target)
        out = cv2.resize(whole, size, interpolation=cv2.INTER_AREA)
    seconds = time.perf_counter() - t0
peak = during.peak_mb - before.peak_mb
print(json.dumps({"peak_mb": peak, "seconds": seconds, "shape": out.shape}))
"""


def make_images(folder: Path) -> dict[str, Path]:
    folder.mkdir(parents=True, exist_ok=True)
    out = {}
    bomb = np.zeros((19000, 19000), np.uint8)
    bomb[::97] = 200
    out["bomb gray 19000x19000"] = folder / "bomb_gray.png"
    cv2.imwrite(str(out["bomb gray 19000x19000"]), bomb, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    out["bomb RGB 19000x19000"] = folder / "bomb_rgb.png"
    cv2.imwrite(
        str(out["bomb RGB 19000x19000"]),
        np.repeat(bomb[..., None], 3, axis=2),
        [cv2.IMWRITE_PNG_COMPRESSION, 9],
    )
    del bomb
    rng = np.random.default_rng(0)
    small = rng.integers(0, 256, (600, 800, 3)).astype(np.uint8)
    photo = cv2.resize(small, (8000, 6000), interpolation=cv2.INTER_CUBIC)
    photo = np.clip(photo + rng.normal(0, 3, photo.shape), 0, 255).astype(np.uint8)
    out["photo RGB 8000x6000"] = folder / "photo.png"
    cv2.imwrite(str(out["photo RGB 8000x6000"]), photo)
    cv2.imwrite(str(folder / "tiny.png"), small[:32, :32])
    return out


def measure(path: Path, how: str, gray: bool, tiny: Path) -> dict:
    """One decode in a fresh process (its messages into ``decode.log`` beside ``tiny``)."""
    log_file = tiny.parent / "decode.log"
    cmd = [sys.executable, "-c", CHILD, path, how, "gray" if gray else "rgb", tiny, str(TARGET_PX)]
    r = bh.run_command(cmd, log_file)
    if r.returncode != 0:
        raise SystemExit(f"{how} decode of {path} failed ({r.returncode}); see {log_file}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    bh.add_common_arguments(ap, keep_help="keep the test images in this folder")
    args = ap.parse_args()
    with bh.work_folder(args.keep, "bench-decode-") as folder:
        files = make_images(folder)
        rows = []
        for label, path in files.items():
            size_mb = path.stat().st_size / 1e6
            for gray in (True, False):
                whole = measure(path, "whole", gray, folder / "tiny.png")
                ours = measure(path, "ours", gray, folder / "tiny.png")
                rows.append(
                    [
                        f"{label} ({size_mb:.1f} MB)",
                        "gray" if gray else "RGB",
                        f"{whole['peak_mb']:.0f}",
                        f"{ours['peak_mb']:.0f}",
                        f"{ours['peak_mb'] / max(whole['peak_mb'], 1):.2f}",
                        f"{whole['seconds']:.1f}",
                        f"{ours['seconds']:.1f}",
                        f"{ours['seconds'] / whole['seconds']:.2f}",
                    ]
                )
                print(rows[-1], flush=True)
    header = [
        "image (file size)",
        "decoded as",
        "whole MB",
        "ours MB",
        "memory ours/whole",
        "whole s",
        "ours s",
        "time ours/whole",
    ]
    section = "\n".join(
        [
            SECTION_TITLE,
            "",
            "`python benchmarks/bench_decode.py` — decoding a large PNG to the extractor's size "
            f"(largest side {TARGET_PX} px): `load_image` (PNGs of 4 Mpx and more, shrunk 4x "
            "or more, are decoded band by band into the reduced size) against OpenCV decoding "
            "the whole image, then `cv2.resize`. Peak: the process's maximum resident set "
            "above what it held before the decode. Each figure from its own fresh process, "
            "measured in the same run.",
            "",
            f"Machine: {bh.machine_info()}.",
            "",
            bh.md_table(header, rows),
            "",
        ]
    )
    bh.write_section(args.out, section, SECTION_TITLE)


if __name__ == "__main__":
    main()
