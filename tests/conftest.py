"""Shared fixtures: paths to the real datasets, and seeded synthetic image sets."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
DATASETS = REPO.parent / "shared" / "datasets"


def dataset(name: str) -> Path:
    """Path to ``../shared/datasets/<name>``; skips the test, with the reason, when absent."""
    path = DATASETS / name
    if not path.exists():
        pytest.skip(f"real dataset {path} is absent (it lives outside the repository)")
    return path


def texture(size_px: int = 1024, seed: int = 0) -> np.ndarray:
    """A photo texture (scikit-image's astronaut and coffee), tiled, RGB uint8."""
    from skimage import data

    rng = np.random.default_rng(seed)
    a = cv2.resize(data.astronaut(), (size_px // 2, size_px // 2), interpolation=cv2.INTER_AREA)
    b = cv2.resize(data.coffee(), (size_px // 2, size_px // 2), interpolation=cv2.INTER_AREA)
    tex = np.block([[[a], [b]], [[b[::-1]], [a[:, ::-1]]]]).reshape(size_px, size_px, 3)
    noise = rng.normal(0, 4, tex.shape)
    return np.clip(tex + noise, 0, 255).astype(np.uint8)


def planar_views(n: int, size: tuple[int, int] = (480, 360), seed: int = 0) -> list[np.ndarray]:
    """``n`` views of a textured plane related by mild homographies (ground truth: the
    homographies), RGB uint8, ``size`` = (width, height) in px."""
    rng = np.random.default_rng(seed)
    tex = texture(1024, seed)
    w, h = size
    views = []
    for i in range(n):
        cx, cy = 512 + 30 * i, 512 + 10 * np.sin(i)
        src = np.float32(
            [[cx - 300, cy - 220], [cx + 300, cy - 220], [cx + 300, cy + 220], [cx - 300, cy + 220]]
        )
        src += rng.uniform(-25, 25, src.shape).astype(np.float32)
        dst = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
        H = cv2.getPerspectiveTransform(src, dst)
        views.append(cv2.warpPerspective(tex, H, (w, h), flags=cv2.INTER_LINEAR))
    return views


def write_views(folder: Path, views: list[np.ndarray], suffix: str = ".png") -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, v in enumerate(views):
        p = folder / f"view_{i:02d}{suffix}"
        cv2.imwrite(str(p), cv2.cvtColor(v, cv2.COLOR_RGB2BGR))
        paths.append(p)
    return paths


@pytest.fixture
def planar_dir(tmp_path: Path) -> Path:
    """A folder of 4 synthetic planar views, 480x360 PNG."""
    folder = tmp_path / "images"
    write_views(folder, planar_views(4))
    return folder


@pytest.fixture(scope="session")
def still_life(tmp_path_factory) -> Path:
    """The default sample scene, rendered once per test session (about 20 s)."""
    from mvs_cli.sample import DEFAULT_SCENE, write_scene

    out = tmp_path_factory.mktemp("sample") / DEFAULT_SCENE
    write_scene(DEFAULT_SCENE, out)
    return out


@pytest.fixture(scope="session")
def still_life_ws(still_life: Path, tmp_path_factory):
    """A workspace of the default sample scene with features and matches (default preset).
    Shared by the session: tests that run later stages in it use :func:`still_life_copy`."""
    from mvs_cli.config import load_config
    from mvs_cli.pipeline.runner import run_pipeline
    from mvs_cli.workspace import Workspace

    ws = Workspace(tmp_path_factory.mktemp("still_life_ws") / "ws")
    run_pipeline(ws, load_config(), still_life / "images", until="match")
    return ws


@pytest.fixture
def still_life_copy(still_life_ws, tmp_path: Path):
    """A copy of :func:`still_life_ws` of a test's own, to run stages in."""
    import shutil

    from mvs_cli.workspace import Workspace

    shutil.copytree(still_life_ws.root, tmp_path / "ws")
    return Workspace(tmp_path / "ws")


def small_config():
    """The fast preset at 320 px with few sources: the whole pipeline in about 15 s."""
    import dataclasses

    from mvs_cli.config import load_config

    cfg = load_config("fast")
    return dataclasses.replace(
        cfg,
        features=dataclasses.replace(cfg.features, max_image_size_px=320),
        sfm=dataclasses.replace(cfg.sfm, num_threads=1),
        undistort=dataclasses.replace(cfg.undistort, max_image_size_px=320),
        depth=dataclasses.replace(cfg.depth, num_sources=3, coarse_iterations=1),
    )


@pytest.fixture(scope="session")
def small_finished_ws(still_life: Path, tmp_path_factory):
    """Eight views of the sample scene through the whole pipeline with :func:`small_config`
    (mesh included), shared by the session: read it, do not change it."""
    import shutil

    from mvs_cli.pipeline.runner import run_pipeline
    from mvs_cli.workspace import Workspace

    base = tmp_path_factory.mktemp("small_finished")
    images = base / "images"
    images.mkdir()
    for p in sorted((still_life / "images").iterdir())[:8]:
        shutil.copy2(p, images / p.name)
    ws = Workspace(base / "ws")
    run_pipeline(ws, small_config(), images)
    return ws
