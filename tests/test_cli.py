"""The command line: help, the main job, and one test per bad-input case (exit 2, one line)."""

from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from mvs_cli.cli import cli

from conftest import planar_views, write_views


def _command(name: str) -> click.Command:
    """The command ``mvs name`` (a stage's is made from the pipeline table when asked for)."""
    found = cli.get_command(click.Context(cli), name)
    assert found is not None, name
    return found


def invoke(*args: str):
    return CliRunner().invoke(cli, [str(a) for a in args])


def error_line(result) -> str:
    lines = [ln for ln in result.stderr.splitlines() if ln.startswith("mvs: error:")]
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.stderr
    return lines[0]


def test_help_lists_commands_with_descriptions():
    res = invoke("--help")
    assert res.exit_code == 0
    commands = ("features", "match", "run", "sample", "config", "undistort", "depth", "fuse")
    for name in (*commands, "mesh", "mesh-eval"):
        line = next(ln for ln in res.output.splitlines() if ln.strip().startswith(name + " "))
        assert len(line.split(None, 1)[1]) > 10 and "..." not in line


SMALL = (
    "--preset",
    "fast",
    "--features-max-image-size-px",
    "400",
    "--max-num-features",
    "1500",
)


@pytest.mark.slow
def test_run_the_pipeline(tmp_path: Path, still_life: Path):
    ws = tmp_path / "ws"
    small_dense = tmp_path / "small.yaml"  # small depth maps: this tests the chain, not quality
    small_dense.write_text("undistort:\n  max_image_size_px: 240\n")
    res = invoke("run", still_life / "images", ws, *SMALL, "--config", small_dense)
    assert res.exit_code == 0, res.output
    assert f"mesh: {ws / 'mesh' / 'mesh.ply'}" in res.output
    assert f"textured model: {ws / 'mesh' / 'textured.obj'}" in res.output
    assert res.output.rstrip().endswith(f"report: {ws / 'report' / 'index.html'}")
    assert "registered_images 20" in res.output
    assert (ws / "database.db").is_file() and (ws / "workspace.json").is_file()
    assert (ws / "sparse" / "native" / "0" / "images.bin").is_file()
    assert len(list((ws / "depth").glob("*.npz"))) == 20
    assert "max_image_size_px: 400" in (ws / "config.yaml").read_text()
    import trimesh

    mesh = trimesh.load(ws / "mesh" / "mesh.ply")
    assert len(mesh.faces) > 10_000
    again = invoke("run", still_life / "images", ws, *SMALL, "--config", small_dense)
    assert again.output.count("up to date (use --force to redo)") == 8
    assert again.output.count("  up to date  ") == 8  # the summary table's rows


@pytest.fixture
def images(tmp_path: Path) -> Path:
    folder = tmp_path / "images"
    write_views(folder, planar_views(2, (240, 180)))
    return folder


def test_missing_folder(tmp_path: Path):
    res = invoke("features", tmp_path / "nope", tmp_path / "ws")
    assert res.exit_code == 2
    assert "image folder" in error_line(res) and "nope does not exist" in error_line(res)


def test_empty_folder(tmp_path: Path):
    (tmp_path / "e").mkdir()
    res = invoke("features", tmp_path / "e", tmp_path / "ws")
    assert res.exit_code == 2 and "is empty" in error_line(res)


def test_fewer_than_two_readable(tmp_path: Path, images: Path):
    (images / "view_01.png").write_bytes(b"")
    res = invoke("features", images, tmp_path / "ws")
    assert res.exit_code == 2
    assert "1 readable image(s), at least 2" in error_line(res)
    assert "view_01.png" in error_line(res)


@pytest.mark.parametrize(
    "name, content, reason",
    [
        ("zero.jpg", b"", "empty file (0 bytes)"),
        ("corrupt.png", b"\x89PNG\r\n\x1a\n" + b"\x00" * 200, "not an image, or corrupt"),
        ("notes.txt", b"hello", "unsupported format (.txt)"),
        ("raw.heic", b"\x00" * 64, "unsupported format (.heic)"),
        ("trunc.jpg", None, "cannot be decoded"),
    ],
)
def test_bad_files_are_skipped_with_a_warning(tmp_path: Path, images: Path, name, content, reason):
    if content is None:  # a truncated JPEG: valid header, data cut short
        (p,) = write_views(tmp_path / "j", planar_views(1, (240, 180)), suffix=".jpg")
        content = p.read_bytes()[:800]
    (images / name).write_bytes(content)
    res = invoke("features", images, tmp_path / "ws")
    assert res.exit_code == 0, res.output
    warning = next(ln for ln in res.stderr.splitlines() if name in ln)
    assert warning.startswith("W skipping") and reason in warning
    assert "images 2" in res.output


def test_an_up_to_date_features_stage_does_not_repeat_its_warnings(tmp_path: Path, images: Path):
    (images / "notes.txt").write_bytes(b"hello")
    first = invoke("features", images, tmp_path / "ws")
    assert first.exit_code == 0 and "notes.txt" in first.stderr
    again = invoke("features", images, tmp_path / "ws")
    assert again.exit_code == 0, again.output
    assert "up to date" in again.output + again.stderr
    assert "notes.txt" not in again.stderr


def test_mixed_sizes_get_separate_cameras(tmp_path: Path, images: Path):
    write_views(images / "small", planar_views(2, (200, 150)))
    res = invoke("features", images, tmp_path / "ws")
    assert res.exit_code == 0 and "cameras 2" in res.output
    res = invoke("features", images, tmp_path / "ws2", "--camera-mode", "single")
    assert res.exit_code == 2 and "--camera-mode single" in error_line(res)


def test_large_image_is_downscaled(tmp_path: Path, images: Path, monkeypatch):
    """A 4000 x 3000 photo reaches SIFT at 800 x 600 (--max-image-size-px 800), the small
    ones at their own size; its camera and keypoints stay in the photo's pixels."""
    import cv2
    import numpy as np

    from mvs_cli import sift
    from mvs_cli.io.database import open_database

    big = cv2.resize(planar_views(1, (400, 300))[0], (4000, 3000))
    cv2.imwrite(str(images / "big.jpg"), big)
    seen: list[tuple[int, ...]] = []  # the shapes SIFT was given, in this process
    real_call = sift._Extractor.__call__

    def spy(self, gray):
        seen.append(gray.shape)
        return real_call(self, gray)

    monkeypatch.setattr(sift._Extractor, "__call__", spy)
    ws = tmp_path / "ws"
    res = invoke("features", images, ws, "--max-image-size-px", "800", "--num-threads", "1")
    assert res.exit_code == 0 and "images 3" in res.output, res.output
    assert sorted(seen) == [(180, 240), (180, 240), (600, 800)], seen
    with open_database(ws / "database.db") as db:
        (image,) = [im for im in db.read_all_images() if im.name == "big.jpg"]
        cam = db.read_camera(image.camera_id)
        kp = db.read_keypoints(image.image_id)
    assert (cam.width, cam.height) == (4000, 3000)
    # scaled back to the photo's pixels: spread over it, not over its top-left 800 x 600
    assert len(kp) > 100 and kp[:, 0].max() > 3000 and kp[:, 1].max() > 2200
    assert np.all(kp[:, :2] >= 0) and kp[:, 0].max() <= 4000 and kp[:, 1].max() <= 3000


def test_workspace_not_writable(tmp_path: Path, images: Path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    res = invoke("features", images, blocker / "ws")
    assert res.exit_code == 2 and f"workspace {blocker / 'ws'} is not writable" in error_line(res)
    res = invoke("features", images, blocker)
    assert res.exit_code == 2 and "is not a folder" in error_line(res)


def test_bad_options_name_the_option(tmp_path: Path, images: Path):
    res = invoke(
        "features",
        images,
        tmp_path / "ws",
        "--camera-model",
        "PINHOLE",
        "--camera-params",
        "500,500,120",
    )
    assert res.exit_code == 2 and "--camera-params: PINHOLE takes 4 values" in error_line(res)
    res = invoke("features", images, tmp_path / "ws", "--camera-params", "a,b")
    assert res.exit_code == 2 and "--camera-params: expected a number" in error_line(res)
    bad = tmp_path / "bad.yaml"
    bad.write_text("features:\n  max_featurs: 3\n")
    res = invoke("features", images, tmp_path / "ws", "--config", bad)
    assert res.exit_code == 2 and "bad.yaml: unknown key features.max_featurs" in error_line(res)
    res = invoke("features", images, tmp_path / "ws", "--max-num-features", "3")
    assert error_line(res) == "mvs: error: --max-num-features = 3 must be >= 16"
    res = invoke("run", images, tmp_path / "ws", "--depth-seed", "-1")
    assert error_line(res) == "mvs: error: --depth-seed = -1 must be >= 0"


def test_match_without_features(tmp_path: Path):
    res = invoke("match", tmp_path / "ws")
    assert res.exit_code == 2 and "run `mvs features IMAGES" in error_line(res)
    assert not (tmp_path / "ws").exists()


def test_verbose_shows_traceback(tmp_path: Path):
    res = invoke("-v", "features", tmp_path / "nope", tmp_path / "ws")
    assert res.exit_code == 2 and "Traceback" in res.stderr


@pytest.mark.slow
def test_nothing_computed_is_lost_on_bad_rerun(tmp_path: Path, still_life: Path):
    ws = tmp_path / "ws"
    assert invoke("run", still_life / "images", ws, *SMALL, "--until", "sfm").exit_code == 0
    before = (ws / "database.db").read_bytes()
    model = (ws / "sparse" / "native" / "0" / "images.bin").read_bytes()
    (tmp_path / "empty").mkdir()
    res = invoke("run", tmp_path / "empty", ws, *SMALL, "--until", "sfm")
    assert res.exit_code == 2
    assert (ws / "database.db").read_bytes() == before
    assert (ws / "sparse" / "native" / "0" / "images.bin").read_bytes() == model
    manifest = (ws / "workspace.json").read_text()
    assert '"match"' in manifest and '"sfm"' in manifest


def test_config_command(tmp_path: Path):
    res = invoke("config", "--preset", "high")
    assert res.exit_code == 0 and "max_image_size_px: 1600" in res.output  # its depth maps
    assert "coarse_iterations: 4" in res.output
    res = invoke("config", "--docs")
    assert "max_image_size_px = 2000 [px]: largest image side" in res.output
    assert "ba_max_iterations = 50 [count]: " in res.output and "; >= 1" in res.output


def _option_names(command) -> set[str]:
    """The --options a command shows (hidden old spellings left out)."""
    opts = [
        o
        for p in command.params
        if not getattr(p, "hidden", False)
        for o in [*p.opts, *getattr(p, "secondary_opts", [])]
    ]
    return {o for o in opts if o.startswith("--")}


COMMON_OPTIONS = {"--preset", "--config", "--force", "--help"}
EXTRA_OPTIONS = {
    "features": {"--scheduler", "--dask-workers"},
    "match": set(),
    "sfm": {"--known-poses", "--check"},
    "undistort": set(),
    "depth": {"--image", "--scheduler", "--dask-workers"},
    "fuse": {"--image"},
    "mesh": set(),
}


@pytest.mark.parametrize("stage", list(EXTRA_OPTIONS))
def test_every_setting_has_an_option_and_every_option_a_setting(stage):
    """A stage command's options are its section's keys (dashes for underscores), its own
    extras and the common ones; booleans also have --no-<key>."""
    from mvs_cli.config import SECTIONS, settings_of

    settings = settings_of(SECTIONS[stage])
    want = {"--" + s.key.replace("_", "-") for s in settings}
    want |= {"--no-" + s.key.replace("_", "-") for s in settings if s.base is bool}
    got = _option_names(_command(stage)) - COMMON_OPTIONS - {"-h"}
    assert got == want | EXTRA_OPTIONS[stage]
    blocks = _help_blocks(invoke(stage, "--help").output)
    for s in settings:  # each option's help gives its doc, its unit and its default
        text = blocks["--" + s.key.replace("_", "-")]
        assert " ".join(s.doc.split()) in text, (s.key, text)
        if s.unit:
            assert f" [{s.unit}];" in text, (s.key, text)
        assert text.endswith(f"; default {_shown(s.default)}."), (s.key, text)


def _help_blocks(help_text: str) -> dict[str, str]:
    """An option's help text on the rendered --help page, by its first flag, the lines that
    click wrapped joined by single spaces."""
    import re

    blocks: dict[str, list[str]] = {}
    current = None
    for line in help_text.splitlines():
        if line.startswith("  -"):
            opts, *rest = re.split(r"\s{2,}", line.strip(), maxsplit=1)
            current = blocks.setdefault(opts.split()[0].split("/")[0], [])
            current += rest
        elif line.startswith("      ") and current is not None:
            current.append(line.strip())
        else:
            current = None
    return {flag: " ".join(" ".join(parts).split()) for flag, parts in blocks.items()}


def _shown(value) -> str:
    """A default as the help should give it: none, an enum's value, a list comma-joined."""
    import enum

    if value is None:
        return "none"
    if isinstance(value, enum.Enum):
        return str(value.value)
    if isinstance(value, (list, tuple)):
        return ",".join(_shown(v) for v in value)
    return str(value)


def test_run_has_every_setting_of_every_stage():
    from mvs_cli.config import SECTIONS, settings_of
    from mvs_cli.pipeline.runner import STAGE_NAMES, STAGES

    # every stage's section is a config section, and `--until` offers the table's steps
    assert {s.section for s in STAGES} <= set(SECTIONS)
    until = next(p for p in _command("run").params if p.name == "until")
    assert tuple(until.type.choices) == STAGE_NAMES
    keys = [s for st in SECTIONS for s in settings_of(SECTIONS[st])]
    shared = {s.key for s in keys if sum(t.key == s.key for t in keys) > 1}
    assert {"seed", "engine", "max_image_size_px", "num_threads"} <= shared
    want = set()
    for s in keys:
        name = (f"{s.section}_{s.key}" if s.key in shared else s.key).replace("_", "-")
        want.add("--" + name)
        if s.base is bool:
            want.add("--no-" + name)
    own = {"-h", "--until", "--report", "--no-report", "--json", "--scheduler", "--dask-workers"}
    got = _option_names(_command("run")) - COMMON_OPTIONS - own
    assert got == want


def test_a_rerun_without_options_keeps_the_workspace_settings(tmp_path: Path, images: Path):
    ws = tmp_path / "ws"
    first = invoke("features", images, ws, "--preset", "fast", "--max-image-size-px", "200")
    assert first.exit_code == 0, first.output
    assert invoke("features", images, ws).output.startswith("features: up to date")
    shown = invoke("config", ws).output
    assert "max_image_size_px: 200" in shown and "max_num_features: 4096" in shown  # fast's
    assert "max_image_size_px: 640" in shown  # fast's undistort, for the stages still to run
    changed = invoke("features", images, ws, "--max-num-features", "1000")
    assert changed.exit_code == 0 and "up to date" not in changed.output
    shown = invoke("config", ws).output
    assert "max_num_features: 1000" in shown and "max_image_size_px: 200" in shown
    # a preset replaces the workspace's settings
    assert "max_image_size_px: 2000" in invoke("config", ws, "--preset", "default").output
    res = invoke("config", tmp_path / "new")
    assert res.exit_code == 2 and "has no settings yet" in error_line(res)


# (command, its arguments, the old spelling's arguments, section, key, the resolved value)
OLD_SPELLINGS = [
    ("features", ["IMG", "WS"], ["--max-image-size", "800"], "features", "max_image_size_px", 800),
    ("features", ["IMG", "WS"], ["--max-features", "500"], "features", "max_num_features", 500),
    ("match", ["WS"], ["--overlap", "7"], "match", "sequential_overlap", 7),
    ("match", ["WS"], ["--num-neighbors", "9"], "match", "retrieval_num_images", 9),
    ("match", ["WS"], ["--no-guided"], "match", "guided_matching", False),
    ("undistort", ["WS"], ["--max-image-size", "640"], "undistort", "max_image_size_px", 640),
    ("depth", ["WS"], ["--workers", "1"], "depth", "num_workers", 1),
    ("depth", ["WS"], ["--depth-seed", "3"], "depth", "seed", 3),
    ("mesh", ["WS"], ["--smooth", "2"], "mesh", "smooth_iterations", 2),
    ("mesh", ["WS"], ["--format", "obj", "--format", "glb"], "mesh", "formats", ("obj", "glb")),
    ("run", ["IMG", "WS"], ["--max-image-size", "800"], "features", "max_image_size_px", 800),
    ("run", ["IMG", "WS"], ["--overlap", "4"], "match", "sequential_overlap", 4),
    ("run", ["IMG", "WS"], ["--smooth", "1"], "mesh", "smooth_iterations", 1),
]  # fmt: skip


def _resolved(command: str, args: list[str]):
    """The settings a command resolves from ``args`` (parsed by click, not run)."""
    from mvs_cli import options
    from mvs_cli.cli.common import RUN_SECTIONS, resolve

    cmd = _command(command)
    ctx = cmd.make_context(command, list(args))
    flags = {k: v for k, v in ctx.params.items() if "__" in k}
    sections = RUN_SECTIONS if command == "run" else (command,)
    left = dict(flags)
    overrides, labels = options.overrides_from(left, sections)
    return resolve(None, None, sections, flags), labels


def _plain(value):
    import enum

    if isinstance(value, tuple):
        return tuple(_plain(v) for v in value)
    return value.value if isinstance(value, enum.Enum) else value


@pytest.mark.parametrize(("command", "args", "old", "section", "key", "value"), OLD_SPELLINGS)
def test_an_old_spelling_still_works_and_warns_once(
    command, args, old, section, key, value, monkeypatch, caplog
):
    from mvs_cli import options
    from mvs_cli.cli.common import RUN_SECTIONS

    monkeypatch.setattr(options, "_warned", set())
    with caplog.at_level("WARNING", logger="mvs_cli.options"):
        cfg, labels = _resolved(command, [*old, *args])
        _resolved(command, [*old, *args])
    assert _plain(getattr(getattr(cfg, section), key)) == value
    assert labels[(section, key)] == old[0].replace("--no-", "--")  # messages name it
    sections = RUN_SECTIONS if command == "run" else (command,)
    new = next(o for o in options.section_options(sections) if o.param == f"{section}__{key}")
    warned = [r.getMessage() for r in caplog.records]
    assert len(warned) == 1  # once, though given twice
    assert warned[0].startswith(f"{old[0].replace('--no-', '--')} is now {new.flag}:")
    # hidden: the help shows the new spelling only
    help_text = invoke(command, "--help").output
    assert f"{old[0]} " not in help_text and f"{new.flag.split('/')[0]}" in help_text


def test_an_old_and_a_new_spelling_together_are_refused():
    from mvs_cli.errors import ConfigError

    with pytest.raises(ConfigError, match="--max-image-size is the old spelling of"):
        _resolved("features", ["--max-image-size", "800", "--max-image-size-px", "900", "I", "W"])


def test_a_list_option_may_be_repeated_or_comma_separated():
    for args in (["--formats", "obj", "--formats", "glb"], ["--formats", "obj,glb"]):
        cfg, _ = _resolved("mesh", [*args, "WS"])
        assert _plain(cfg.mesh.formats) == ("obj", "glb")
    cfg, _ = _resolved("mesh", ["WS"])
    assert _plain(cfg.mesh.formats) == ("ply",)


def test_a_bad_value_under_an_old_spelling_is_one_line_naming_it(tmp_path):
    res = invoke("undistort", str(tmp_path / "ws"), "--max-image-size", "5")
    assert res.exit_code == 2, res.output
    assert "--max-image-size" in res.output and "Traceback" not in res.output


@pytest.mark.parametrize("command", ["run", "batch"])
def test_run_help_gives_its_own_options_first_then_each_stage_s(command):
    from mvs_cli.config import SECTIONS

    lines = invoke(command, "--help").output.splitlines()
    headings = [i for i, line in enumerate(lines) if line and not line.startswith(" ")]
    names = [lines[i] for i in headings]
    first = names.index("Options:")
    assert names[first + 1 :] == [f"{s} settings:" for s in SECTIONS]
    own = lines[headings[first] : headings[first + 1]]
    assert len(own) <= 40  # one screen
    assert any(line.lstrip().startswith("--preset") for line in own)
    assert not any("--max-num-features" in line for line in own)
    features = lines[headings[first + 1] : headings[first + 2]]
    assert any(line.lstrip().startswith("--max-num-features") for line in features)
