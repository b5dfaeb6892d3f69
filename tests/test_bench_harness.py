"""The benchmarks' harness (``benchmarks/harness.py``): tables, the ``BENCHMARKS.md`` section
writer, the timing helper and the subprocess runner.

Tier 1: no dataset, no pipeline; the runner runs a trivial ``python -c``.
"""

from __future__ import annotations

import importlib.util
import sys
import time
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parent.parent / "benchmarks"


@pytest.fixture(scope="module")
def bh():
    """``benchmarks/harness.py`` as a module (the scripts import it as a sibling)."""
    spec = importlib.util.spec_from_file_location("harness", BENCHMARKS / "harness.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["harness"] = module  # dataclasses look their module up
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.modules.pop("harness", None)


DOC = (
    "# Benchmarks\n"
    "\n"
    "## First\n"
    "\n"
    "first body\n"
    "| a | b |\n"
    "\n"
    "## Second (kept)\n"
    "\n"
    "second body, trailing spaces   \n"
    "## Third\n"
    "\n"
    "third body\n"
)


# ---- tables and numbers ----------------------------------------------------------------------


def test_md_table_has_a_header_a_rule_and_a_row_each(bh):
    text = bh.md_table(["name", "s"], [["temple", "1.5"], ["dino", "12.0"]])
    assert text.splitlines() == [
        "| name | s |",
        "|---|---|",
        "| temple | 1.5 |",
        "| dino | 12.0 |",
    ]


def test_text_table_pads_columns_to_their_widest_cell(bh):
    lines = bh.text_table(["a", "seconds"], [["long name", "1"], ["x", "22"]]).splitlines()
    assert lines == [
        "a          seconds",
        "---------  -------",
        "long name  1      ",
        "x          22     ",
    ]
    assert len({len(ln) for ln in lines}) == 1


def test_table_prints_text_and_returns_markdown(bh, capsys):
    md = bh.table(["k"], [["v"]])
    assert md == "| k |\n|---|\n| v |"
    assert capsys.readouterr().out == "k\n-\nv\n"


def test_numbers_ratios_and_verdicts(bh):
    assert bh.num(0.12345) == "0.123"
    assert bh.num(2.25, 1) == "2.2"  # round half to even, as f-strings do
    assert bh.num(7, 0) == "7"
    assert bh.num(None) == bh.MISSING == "–"
    assert bh.num(float("nan"), 2) == "–"
    assert bh.num(float("inf"), missing="-") == "-"
    assert bh.ratio(3.0, 4.0) == "0.75"
    assert bh.ratio(1.0, 3.0, 3) == "0.333"
    assert bh.ratio(1.0, 0.0) == "–"
    assert bh.ratio(None, 2.0, missing="n/a") == "n/a"
    assert [bh.verdict(v) for v in (True, False, None)] == ["PASS", "FAIL", "n/a"]
    rows = bh.target_rows([("a < 1", "0.5", True), ("b", "2", False)])
    assert rows == [["a < 1", "0.5", "PASS"], ["b", "2", "FAIL"]]
    block = bh.targets_block(rows, echo=False)
    assert block[0] == "Targets:" and block[-1] == ""
    assert block[2].splitlines()[0] == "| target | measured | verdict |"


# ---- the section writer ----------------------------------------------------------------------


def _sections(text: str) -> dict[str, str]:
    """Heading line -> the text up to the next heading."""
    out: dict[str, str] = {}
    title = None
    for ln in text.splitlines(keepends=True):
        if ln.startswith(("## ", "# ")):
            title = ln.rstrip()
            out[title] = ""
        out[title] += ln
    return out


def test_replace_section_replaces_only_its_own_section(bh):
    new = bh.replace_section(DOC, "## Second (kept)\n\nnew body\n", "## Second (kept)")
    before, after = _sections(DOC), _sections(new)
    assert list(after) == list(before)
    assert after["## Second (kept)"] == "## Second (kept)\n\nnew body\n\n"
    for title in ("# Benchmarks", "## First", "## Third"):
        assert after[title] == before[title]  # byte for byte, trailing spaces and all
    assert new.endswith("## Third\n\nthird body\n")


def test_replace_section_last_section_and_appending(bh):
    new = bh.replace_section(DOC, "## Third\n\nx\n", "## Third")
    assert new == DOC[: DOC.index("## Third")] + "## Third\n\nx\n"
    appended = bh.replace_section(DOC, "## Fourth\n\ny\n", "## Fourth")
    assert appended == DOC + "\n## Fourth\n\ny\n"
    assert bh.replace_section("", "## New\n", "## New") == "# Benchmarks\n\n## New\n"


def test_a_new_section_goes_before_the_heading_asked_for(bh):
    new = bh.replace_section(DOC, "## Inserted\n\nz\n", "## Inserted", before="## Second (kept)")
    titles = list(_sections(new))
    assert titles == ["# Benchmarks", "## First", "## Inserted", "## Second (kept)", "## Third"]
    assert _sections(new)["## Inserted"] == "## Inserted\n\nz\n\n"
    assert new.replace("## Inserted\n\nz\n\n", "") == DOC
    # an existing section is replaced in place, wherever `before` is
    again = bh.replace_section(new, "## Inserted\n\nw\n", "## Inserted", before="## First")
    assert list(_sections(again)) == titles
    assert again == new.replace("## Inserted\n\nz\n", "## Inserted\n\nw\n")
    # `before` absent: appended
    tail = bh.replace_section(DOC, "## Inserted\n", "## Inserted", before="## Nowhere")
    assert tail == DOC + "\n## Inserted\n"


def test_write_section_writes_the_file(bh, tmp_path):
    path = tmp_path / "BENCHMARKS.md"
    path.write_text(DOC)
    bh.write_section(path, "## First\n\nrewritten\n", "## First")
    text = path.read_text()
    assert _sections(text)["## First"] == "## First\n\nrewritten\n\n"
    assert text.split("## Second (kept)", 1)[1] == DOC.split("## Second (kept)", 1)[1]
    fresh = tmp_path / "new.md"
    bh.write_section(fresh, "## Only\n", "## Only")
    assert fresh.read_text() == "# Benchmarks\n\n## Only\n"


# ---- timing ----------------------------------------------------------------------------------


def test_timed_counts_repeats_and_leaves_the_warm_up_out(bh):
    calls = []

    def work() -> int:
        calls.append(time.perf_counter())
        time.sleep(0.02 if len(calls) <= 2 else 0.001)  # the two warm-ups are the slow ones
        return len(calls)

    t = bh.timed(work, repeats=3, warmup=2)
    assert len(calls) == 5
    assert len(t.seconds) == 3 and len(t.cpu_seconds) == 3
    assert t.result == 5
    assert all(0.0005 < s < 0.015 for s in t.seconds)  # none of them a 20 ms warm-up
    assert t.median == sorted(t.seconds)[1]
    assert t.cpu_median <= t.median + 0.01  # sleeping costs no CPU


def test_timed_setup_is_untimed_and_fresh_for_every_run(bh):
    made = []

    def setup() -> list[int]:
        time.sleep(0.02)
        made.append([])
        return made[-1]

    t = bh.timed(lambda x: x.append(1) or len(made), repeats=2, warmup=1, setup=setup)
    assert len(made) == 3 and all(m == [1] for m in made)
    assert t.result == 3
    assert max(t.seconds) < 0.015
    with pytest.raises(ValueError, match="repeats=0"):
        bh.timed(lambda: None, repeats=0)


# ---- the runner ------------------------------------------------------------------------------


def test_run_command_times_a_child_and_reads_its_peak_memory(bh, tmp_path):
    code = (
        "import sys, time\n"
        "block = bytearray(60 * 2**20)  # 60 MiB, touched\n"
        "time.sleep(0.3)\n"
        "print('out'); print('err', file=sys.stderr); sys.exit(3)\n"
    )
    log_file = tmp_path / "child.log"
    r = bh.run_command([sys.executable, "-c", code], log_file)
    assert r.returncode == 3
    assert r.stdout == "out\n"
    assert log_file.read_text() == "err\n"
    assert 0.3 < r.wall_s < 30
    assert r.cpu_s > 0
    assert r.others_cpu_s >= 0
    if r.peak_mb is None:
        pytest.skip("/proc/<pid>/status gives no VmHWM here")
    assert r.samples >= 1
    assert r.peak_mb > 60


def test_run_command_without_capture_sends_both_streams_to_the_log(bh, tmp_path):
    log_file = tmp_path / "both.log"
    log_file.write_text("old\n")
    code = "import sys; print('a', flush=True); print('b', file=sys.stderr)"
    r = bh.run_command([sys.executable, "-c", code], log_file, capture=False, append=False)
    assert r.returncode == 0 and r.stdout == ""
    assert sorted(log_file.read_text().split()) == ["a", "b"]
    assert r.wall_s > 0


def test_dataset_roots_sit_beside_the_checkout(bh):
    repo = BENCHMARKS.parent
    assert repo == bh.REPO_ROOT
    assert repo.parent / "shared" / "datasets" == bh.DATASETS_ROOT
    assert bh.dataset("x/images") == repo.parent / "shared" / "datasets" / "x" / "images"
    assert bh.not_found(repo) is None
    missing = repo / "no such folder"
    assert bh.not_found(missing) == f"{missing} not found"
    assert Path(sys.executable).with_name("mvs") == bh.MVS
