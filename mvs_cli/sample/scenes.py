"""The sample scenes: what is in them, how it is lit, and where the cameras are.

World frame: right-handed, z up, the ground plane is ``z = 0``; lengths are in *world units*
(think of one unit as one metre; the scale is arbitrary, as in any SfM result).

Cameras: one shared PINHOLE camera, on a jittered ring around the scene looking at its
centre (or a short arc of that ring: ``narrow``, ``lawn``), with alternating elevations so
that the camera centres are not coplanar. Poses are
``cam_from_world`` (COLMAP's convention: ``x_cam = R x_world + t``; camera x right, y down,
z forward).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from mvs_cli.errors import SampleSceneError
from mvs_cli.sample import geometry
from mvs_cli.sample.geometry import Part
from mvs_cli.sample.textures import GROUND_MOSAIC, SoftTextureSpec, TextureSpec

FloatArray = NDArray[np.float64]

DEFAULT_SCENE = "still_life"


@dataclass(frozen=True)
class ObjectSpec:
    """One object of a scene.

    Attributes:
        kind: ``"ground"`` (size ``(sx, sy)``), ``"box"`` / ``"wedge"`` (size ``(sx, sy, sz)``),
            ``"sphere"`` (size ``(radius,)``) or ``"cylinder"`` (size ``(radius, height)``).
        name: Unique name, prefix of its parts' names.
        size: World units, see ``kind``.
        position: World position of the object's bottom centre (sphere: its centre).
        yaw_deg: Rotation about the world z axis, degrees.
        textures: Texture names: box: ``+x, -x, +y, -y, +z, -z`` faces; wedge: slope, sides;
            cylinder: side, caps; sphere and ground: one.
        uv_repeat: Times the texture repeats along ``(u, v)`` (sphere, cylinder side, ground).
    """

    kind: str
    name: str
    size: tuple[float, ...]
    position: tuple[float, float, float]
    yaw_deg: float
    textures: tuple[str, ...]
    uv_repeat: tuple[float, float] = (1.0, 1.0)


@dataclass(frozen=True)
class LightSpec:
    """Fixed lighting, the same in every view (so the views are photometrically consistent).

    Attributes:
        sun_azimuth_deg, sun_elevation_deg: Direction *towards* the sun (directional light),
            azimuth counter-clockwise from world +x, elevation above the ground plane.
        ambient: Light reaching every surface (also in shadow), relative to albedo.
        diffuse: Strength of the sun (Lambertian, times ``cos`` of the incidence angle).
        sky_zenith_rgb, sky_horizon_rgb, sky_below_rgb: Background colours (no surface hit)
            for rays looking straight up, at the horizon and downwards, blended smoothly.
    """

    sun_azimuth_deg: float = 35.0
    sun_elevation_deg: float = 55.0
    ambient: float = 0.38
    diffuse: float = 0.78
    sky_zenith_rgb: tuple[float, float, float] = (0.42, 0.60, 0.86)
    sky_horizon_rgb: tuple[float, float, float] = (0.84, 0.89, 0.95)
    sky_below_rgb: tuple[float, float, float] = (0.70, 0.72, 0.74)

    def sun_direction(self) -> FloatArray:
        """Unit vector towards the sun, world frame."""
        az, el = np.deg2rad(self.sun_azimuth_deg), np.deg2rad(self.sun_elevation_deg)
        return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


@dataclass(frozen=True)
class RigSpec:
    """Camera placement and intrinsics.

    Attributes:
        num_views: Number of views on the ring.
        width_px, height_px: Image size in pixels.
        focal_px: Focal length ``fx = fy`` in pixels; the principal point is the image centre
            ``(W / 2, H / 2)`` in COLMAP's pixel convention (top-left pixel centre at 0.5, 0.5).
        distance: Distance from the camera centre to the look-at target, world units.
        elevations_deg: Elevations above the ground, cycled over the views.
        azimuth_start_deg: Azimuth of the first view (counter-clockwise from world +x).
        target: Look-at point, world frame.
        jitter_distance: Relative random change of each view's distance (uniform, +-).
        jitter_target: Random offset of each view's look-at point, world units (uniform, +-).
        jitter_roll_deg: Random roll about each view's optical axis, degrees (uniform, +-).
        jitter_azimuth_deg: Random change of each view's azimuth, degrees (uniform, +-).
        azimuth_span_deg: The arc the views are spread over, ``span * i / num_views`` from the
            first (360: a whole ring).
        layout: ``ring`` (the views above, on a walk around the scene) or ``grid`` (a drone's
            survey: rows of views at ``grid_height`` above the target over the square of
            ``grid_half_extent`` around it, flown as a serpentine, each view pitched
            ``grid_tilt_deg`` from straight down towards its direction of flight).
    """

    num_views: int
    width_px: int = 640
    height_px: int = 480
    focal_px: float = 704.0
    distance: float = 3.3
    elevations_deg: tuple[float, ...] = (25.0, 38.0)
    azimuth_start_deg: float = 0.0
    target: tuple[float, float, float] = (0.0, 0.0, 0.3)
    jitter_distance: float = 0.04
    jitter_target: float = 0.05
    jitter_roll_deg: float = 2.0
    jitter_azimuth_deg: float = 2.0
    azimuth_span_deg: float = 360.0
    layout: str = "ring"
    grid_half_extent: float = 0.7
    grid_height: float = 2.0
    grid_tilt_deg: float = 10.0

    def intrinsics(self) -> FloatArray:
        """The 3x3 camera matrix ``K`` (pixels), COLMAP's pixel convention."""
        return np.array(
            [
                [self.focal_px, 0.0, self.width_px / 2.0],
                [0.0, self.focal_px, self.height_px / 2.0],
                [0.0, 0.0, 1.0],
            ]
        )


@dataclass(frozen=True)
class SceneSpec:
    """Everything that defines a sample scene; its fields are written to scene.json.

    Attributes:
        name, description: As listed by :func:`mvs_cli.sample.list_scenes`.
        seed: Seed of every random choice (textures, camera jitter).
        objects: The scene's objects (world frame).
        textures: Texture name -> how to make it.
        rig: Cameras.
        light: Lighting.
        supersample: Rays per pixel side for anti-aliasing (the image is rendered at this
            multiple of its size and area-averaged); depth is cast at pixel centres.
    """

    name: str
    description: str
    seed: int
    objects: tuple[ObjectSpec, ...]
    textures: dict[str, TextureSpec]
    rig: RigSpec
    light: LightSpec = field(default_factory=LightSpec)
    supersample: int = 2

    def image_names(self) -> list[str]:
        """``view_000.png``, ``view_001.png``, ... in view order."""
        return [f"view_{i:03d}.png" for i in range(self.rig.num_views)]


def _textures() -> dict[str, TextureSpec]:
    photo = {"detail_repeat": 1.0, "detail_strength": 0.22}
    return {
        "ground": TextureSpec(
            GROUND_MOSAIC,
            detail_repeat=1.0,
            detail_strength=0.3,
            mosaic_crop_px=128,
            mosaic_contrast=0.25,
        ),
        "astronaut": TextureSpec("astronaut", **photo),
        "coffee": TextureSpec("coffee", **photo),
        "chelsea": TextureSpec("chelsea", **photo),
        "rocket": TextureSpec("rocket", **photo),
        "hubble": TextureSpec("hubble_deep_field", tint=(1.4, 1.4, 1.4), **photo),
        "ihc": TextureSpec("immunohistochemistry", **photo),
        "camera": TextureSpec("camera", tint=(0.95, 0.9, 0.8), **photo),
        "brick": TextureSpec("brick", tint=(0.95, 0.62, 0.48), detail_repeat=1.0),
        "grass": TextureSpec("grass", tint=(0.62, 0.85, 0.50), detail_repeat=1.0),
        "gravel": TextureSpec("gravel", tint=(0.90, 0.88, 0.80), detail_repeat=1.0),
    }


def _scene_still_life() -> SceneSpec:
    objects = (
        ObjectSpec("ground", "ground", (4.0, 4.0), (0.0, 0.0, 0.0), 0.0, ("ground",)),
        ObjectSpec(
            "box",
            "box",
            (0.9, 0.7, 0.65),
            (-0.35, 0.3, 0.0),
            28.0,
            ("astronaut", "coffee", "chelsea", "rocket", "ihc", "gravel"),
        ),
        ObjectSpec("sphere", "sphere", (0.38,), (0.62, 0.38, 0.38), 15.0, ("coffee",), (1.0, 1.0)),
        ObjectSpec(
            "cylinder",
            "cylinder",
            (0.22, 0.95),
            (0.3, -0.55, 0.0),
            0.0,
            ("camera", "gravel"),
            (1.0, 1.0),
        ),
        ObjectSpec(
            "wedge", "wedge", (0.8, 0.6, 0.42), (-0.6, -0.6, 0.0), -35.0, ("chelsea", "grass")
        ),
        ObjectSpec(
            "box",
            "crate",
            (0.35, 0.35, 0.35),
            (0.75, -0.2, 0.0),
            -12.0,
            ("hubble", "camera", "rocket", "astronaut", "brick", "gravel"),
        ),
    )
    return SceneSpec(
        name="still_life",
        description="still life of a box, sphere, cylinder, ramp and crate on a paved ground"
        " plane; 20 views, 640x480",
        seed=20240601,
        objects=objects,
        textures=_textures(),
        rig=RigSpec(num_views=20),
    )


def _scene_plane_box() -> SceneSpec:
    objects = (
        ObjectSpec("ground", "ground", (4.0, 4.0), (0.0, 0.0, 0.0), 0.0, ("ground",)),
        ObjectSpec(
            "box",
            "box",
            (0.9, 0.7, 0.6),
            (0.0, 0.0, 0.0),
            25.0,
            ("astronaut", "coffee", "chelsea", "rocket", "ihc", "gravel"),
        ),
    )
    return SceneSpec(
        name="plane_box",
        description="one textured box on a paved ground plane; 12 views, 640x480 (quick tests)",
        seed=7,
        objects=objects,
        textures=_textures(),
        rig=RigSpec(
            num_views=12, distance=3.2, elevations_deg=(30.0, 40.0), target=(0.0, 0.0, 0.2)
        ),
    )


def _scene_narrow() -> SceneSpec:
    """plane_box seen from four views 0.5 deg apart on an arc (triangulation angles 0.5-1.5
    deg): a short stereo rig or a distant facade."""
    box = _scene_plane_box()
    return dataclasses.replace(
        box,
        name="narrow",
        description="the plane_box scene from 4 views 0.5 deg apart (narrow baselines); 640x480",
        rig=RigSpec(
            num_views=4,
            distance=3.2,
            elevations_deg=(35.0,),
            target=(0.0, 0.0, 0.2),
            azimuth_start_deg=30.0,
            azimuth_span_deg=2.0,
            jitter_distance=0.0,
            jitter_target=0.0,
            jitter_roll_deg=1.0,
            jitter_azimuth_deg=0.0,
        ),
    )


def _scene_yard() -> SceneSpec:
    """A scene of its own for choosing depth settings, so that the sample scene they are
    reported on (still_life) stays unseen: other objects, places, textures, heights and
    lighting, and 16 views."""
    objects = (
        ObjectSpec("ground", "ground", (4.0, 4.0), (0.0, 0.0, 0.0), 0.0, ("ground",)),
        ObjectSpec(
            "box",
            "tower",
            (0.45, 0.45, 1.1),
            (0.45, 0.4, 0.0),
            -20.0,
            ("rocket", "chelsea", "astronaut", "camera", "gravel", "brick"),
        ),
        ObjectSpec("sphere", "ball", (0.3,), (-0.55, 0.45, 0.3), 40.0, ("hubble",), (1.0, 1.0)),
        ObjectSpec(
            "cylinder", "drum", (0.35, 0.5), (-0.4, -0.5, 0.0), 0.0, ("brick", "grass"), (2.0, 1.0)
        ),
        ObjectSpec("wedge", "ramp", (0.7, 0.5, 0.3), (0.55, -0.55, 0.0), 70.0, ("ihc", "coffee")),
    )
    return SceneSpec(
        name="yard",
        description="a tower, ball, drum and ramp on a paved ground plane, for choosing depth "
        "settings away from still_life; 16 views, 640x480",
        seed=31337,
        objects=objects,
        textures=_textures(),
        rig=RigSpec(
            num_views=16,
            distance=3.4,
            elevations_deg=(22.0, 34.0),
            azimuth_start_deg=10.0,
            target=(0.0, 0.0, 0.35),
        ),
        light=LightSpec(sun_azimuth_deg=200.0, sun_elevation_deg=48.0),
    )


# The lawn scene's layout, world units: the facade's front (y), the point the cameras look
# at (on the facade, below eye height) and their distance from it.
LAWN_FACADE_Y = 5.5
LAWN_TARGET = (0.0, LAWN_FACADE_Y, 0.7)
LAWN_DISTANCE = 5.58  # camera centre to LAWN_TARGET: 5.5 along the ground, about 0.9 up


def _scene_lawn() -> SceneSpec:
    """A facade photographed from a lawn at eye height, the near lawn in the bottom rows.

    Four wall panels (2.4 wide, 3 high; two of them proud of the others, one taller) and a
    planter at their foot, 5.5 units from 9 cameras on a 20 deg arc around a point of the
    facade (2.5 deg of azimuth between neighbours, the elevations alternating: about 3 deg
    triangulation angles on the facade between neighbours, 10 deg four views apart, 20 end
    to end), 1.5-1.7 above the ground and pitched down 8.5-10 deg; a wide-angle lens
    (f = 450 px, 71 x 56 deg). The ground, a low-contrast lawn (grass photo at 12 % of its
    contrast, faint detail layer), reaches under and behind the cameras and fills the bottom
    ~37 % of every view; its nearer half (the bottom ~18 % of the rows) lies 2.2-3.4 units
    away (z-depth), where the tie points find nothing: the sparse points all lie 4.4 units
    or more from every camera, so a depth range from them alone cuts the near lawn off,
    while its pixel-scale texture is left for PatchMatch to match.
    """
    y = LAWN_FACADE_Y

    def panel(name: str, x: float, front: str, proud: float = 0.0, height: float = 3.0):
        depth = 0.4 + proud
        return ObjectSpec(
            "box",
            name,
            (2.4, depth, height),
            (x, y - proud + depth / 2, 0.0),
            0.0,
            ("brick", "brick", "brick", front, "gravel", "gravel"),
        )

    objects = (
        ObjectSpec("ground", "ground", (16.0, 16.0), (0.0, 3.0, 0.0), 0.0, ("lawn",)),
        panel("wall_1", -3.6, "brick"),
        panel("wall_2", -1.2, "rocket", proud=0.3, height=3.4),
        panel("wall_3", 1.2, "ihc"),
        panel("wall_4", 3.6, "chelsea", proud=0.15),
        ObjectSpec(
            "box",
            "planter",
            (1.2, 0.5, 0.55),
            (2.6, y - 0.4, 0.0),
            0.0,
            ("coffee", "coffee", "coffee", "astronaut", "grass", "gravel"),
        ),
    )
    textures = {
        **_textures(),
        "lawn": SoftTextureSpec(
            "grass",
            tint=(0.58, 0.78, 0.42),
            detail_repeat=1.0,
            detail_strength=0.05,
            contrast=0.12,
        ),
    }
    return SceneSpec(
        name="lawn",
        description="a facade seen from a lawn at eye height, the low-contrast near lawn in the "
        "bottom rows of every view (depth ranges that reach it); 9 views, 640x480",
        seed=4242,
        objects=objects,
        textures=textures,
        rig=RigSpec(
            num_views=9,
            focal_px=450.0,
            distance=LAWN_DISTANCE,
            elevations_deg=(8.5, 10.0),
            azimuth_start_deg=-100.0,
            azimuth_span_deg=22.5,
            target=LAWN_TARGET,
            jitter_distance=0.01,
            jitter_target=0.03,
            jitter_roll_deg=1.0,
            jitter_azimuth_deg=0.5,
        ),
        light=LightSpec(sun_azimuth_deg=-115.0, sun_elevation_deg=42.0),
    )


_SCENES = {
    "still_life": _scene_still_life,
    "plane_box": _scene_plane_box,
    "narrow": _scene_narrow,
    "yard": _scene_yard,
    "lawn": _scene_lawn,
}


def scene_names() -> list[str]:
    """Known scene names, the default first."""
    return [DEFAULT_SCENE, *sorted(n for n in _SCENES if n != DEFAULT_SCENE)]


def get_scene(name: str) -> SceneSpec:
    """The scene called ``name``; :class:`SampleSceneError` for an unknown name."""
    try:
        return _SCENES[name]()
    except KeyError:
        raise SampleSceneError(
            f"unknown sample scene {name!r}; known scenes: {', '.join(scene_names())}"
        ) from None


def build_parts(spec: SceneSpec) -> list[Part]:
    """All parts of ``spec``'s objects, in the world frame."""
    parts: list[Part] = []
    for obj in spec.objects:
        R = geometry.rot_z(obj.yaw_deg)
        t = np.asarray(obj.position, dtype=np.float64)
        if obj.kind == "ground":
            sx, sy = obj.size
            local = [
                geometry.quad(
                    obj.name,
                    np.array([-sx / 2, sy / 2, 0.0]),
                    np.array([sx, 0.0, 0.0]),
                    np.array([0.0, -sy, 0.0]),
                    obj.textures[0],
                    obj.uv_repeat,
                )
            ]
        elif obj.kind == "box":
            local = geometry.box(obj.name, obj.size, list(obj.textures))  # type: ignore[arg-type]
        elif obj.kind == "wedge":
            local = geometry.wedge(obj.name, obj.size, obj.textures[0], obj.textures[1])  # type: ignore[arg-type]
        elif obj.kind == "sphere":
            local = [
                geometry.sphere(obj.name, obj.size[0], obj.textures[0], uv_repeat=obj.uv_repeat)
            ]
        elif obj.kind == "cylinder":
            local = geometry.cylinder(
                obj.name,
                obj.size[0],
                obj.size[1],
                obj.textures[0],
                obj.textures[1],
                uv_repeat=obj.uv_repeat,
            )
        else:
            raise ValueError(f"unknown object kind {obj.kind!r}")
        parts.extend(p.transformed(R, t) for p in local)
    geometry.check_parts(parts)
    return parts


def look_at(center: FloatArray, target: FloatArray, roll_deg: float = 0.0) -> FloatArray:
    """``R`` of ``cam_from_world`` for a camera at ``center`` looking at ``target`` (world z up).

    Camera axes (COLMAP): x right, y down, z forward; ``roll_deg`` turns the camera about its
    optical axis (clockwise in the image for a positive angle).
    """
    fwd = target - center
    fwd = fwd / np.linalg.norm(fwd)
    right = np.cross(fwd, np.array([0.0, 0.0, 1.0]))
    right = right / np.linalg.norm(right)
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd])
    a = np.deg2rad(roll_deg)
    c, s = np.cos(a), np.sin(a)
    roll = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return roll @ R


LAYOUTS = ("ring", "grid")


def variant(
    spec: SceneSpec,
    num_views: int | None = None,
    size_px: tuple[int, int] | None = None,
    layout: str | None = None,
) -> SceneSpec:
    """``spec`` seen by ``num_views`` views of ``size_px`` (W, H) on ``layout`` (see
    :class:`RigSpec`): the focal length scales with the width (the same horizontal field of
    view). The scene's name stays; its description says what changed.
    :class:`SampleSceneError` for a count, size or layout out of bounds."""
    rig = spec.rig
    if num_views is not None and not 2 <= num_views <= 10_000:
        raise SampleSceneError(f"--views {num_views}: give 2 to 10000 views")
    if size_px is not None and not (16 <= size_px[0] <= 16384 and 16 <= size_px[1] <= 16384):
        raise SampleSceneError(f"--size {size_px[0]}x{size_px[1]}: give 16 to 16384 px a side")
    if layout is not None and layout not in LAYOUTS:
        raise SampleSceneError(f"--layout {layout}: one of {', '.join(LAYOUTS)}")
    n = rig.num_views if num_views is None else num_views
    w, h = (rig.width_px, rig.height_px) if size_px is None else size_px
    new_rig = dataclasses.replace(
        rig, num_views=n, width_px=w, height_px=h, focal_px=rig.focal_px * w / rig.width_px,
        layout=rig.layout if layout is None else layout,
    )  # fmt: skip
    if new_rig == rig:
        return spec
    what = f"{n} views {w}x{h}" + (f" on a {new_rig.layout}" if new_rig.layout != "ring" else "")
    first = spec.description.split(";")[0]
    return dataclasses.replace(spec, rig=new_rig, description=f"{first}; {what}")


def _grid_poses(rig: RigSpec, rng: np.random.Generator) -> list[tuple[FloatArray, FloatArray]]:
    """A drone's survey (see :class:`RigSpec`): rows x columns about the views' count, the
    rows along x, flown back and forth, views jittered as on the ring."""
    n = rig.num_views
    cols = max(1, int(np.ceil(np.sqrt(n))))
    rows = int(np.ceil(n / cols))
    target0 = np.asarray(rig.target, dtype=np.float64)
    e = rig.grid_half_extent
    xs = np.linspace(-e, e, cols) if cols > 1 else np.zeros(1)
    ys = np.linspace(-e, e, rows) if rows > 1 else np.zeros(1)
    poses = []
    for i in range(n):
        r, c = divmod(i, cols)
        forward = 1.0 if r % 2 == 0 else -1.0
        col = c if forward > 0 else cols - 1 - c
        j = rng.uniform(-1.0, 1.0, size=6)
        step = 2 * e / max(1, cols - 1)
        center = target0 + np.array(
            [
                xs[col] + 0.15 * step * j[0],
                ys[r] + 0.15 * step * j[1],
                rig.grid_height * (1.0 + rig.jitter_distance * j[2]),
            ]
        )
        tilt = np.deg2rad(rig.grid_tilt_deg)
        look = np.array([forward * np.sin(tilt), 0.0, -np.cos(tilt)])
        ground = center + look * (center[2] - target0[2]) / np.cos(tilt)
        # look_at needs a forward direction off the vertical: the tilt gives it
        R = look_at(
            center, ground + rig.jitter_target * np.r_[j[3:5], 0.0], rig.jitter_roll_deg * j[5]
        )
        poses.append((R, -R @ center))
    return poses


def camera_poses(spec: SceneSpec) -> list[tuple[FloatArray, FloatArray]]:
    """``(R, t)`` of ``cam_from_world`` per view (``x_cam = R x_world + t``, world units)."""
    rig = spec.rig
    rng = np.random.default_rng(spec.seed + 1)
    if rig.layout == "grid":
        return _grid_poses(rig, rng)
    target0 = np.asarray(rig.target, dtype=np.float64)
    poses = []
    for i in range(rig.num_views):
        j = rng.uniform(-1.0, 1.0, size=6)
        az = np.deg2rad(
            rig.azimuth_start_deg
            + rig.azimuth_span_deg * i / rig.num_views
            + rig.jitter_azimuth_deg * j[0]
        )
        el = np.deg2rad(rig.elevations_deg[i % len(rig.elevations_deg)])
        dist = rig.distance * (1.0 + rig.jitter_distance * j[1])
        target = target0 + rig.jitter_target * j[2:5]
        center = target + dist * np.array(
            [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]
        )
        R = look_at(center, target, rig.jitter_roll_deg * j[5])
        poses.append((R, -R @ center))
    return poses
