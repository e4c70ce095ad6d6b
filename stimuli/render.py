"""Offscreen rendering of face meshes with pyrender (Mesa EGL, no display).

The study's view (paper section 5.2): the mask rotated ``yaw`` degrees about the
vertical axis (default 30, nose tip towards the viewer's right), a fixed
perspective camera looking down -z, fixed lights, smooth shading and a neutral
background.  A :class:`Framing` (centre and camera distance) decides what the
camera sees, so that an original and its caricatures share one scale: compute
it over the whole group (``Framing.of(original, *caricatures)``) and pass it
to every render.

Antialiasing: pyrender resolves a 4x multisampled framebuffer (Mesa's llvmpipe
supports it); ``RenderSettings.supersample`` adds supersampling on top.
Cartoonization (see :mod:`stimuli.cartoon`) is applied to every image unless
the settings turn it off.

OpenGL platform: PyOpenGL reads ``PYOPENGL_PLATFORM`` once, when it is first
imported.  Creating the first :class:`Renderer` sets it to ``egl`` (Mesa's
software EGL, no display; pyrender pins PyOpenGL 3.1.0, which works with it)
unless it is already set, just before pyrender and OpenGL are imported;
importing this module changes no environment.
"""
from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from generators.camera import Camera
from generators.operators import vertex_normals
from stimuli import cartoon as cartoon_mod
from stimuli.cartoon import Cartoon

OPENGL_PLATFORM = "egl"   # PYOPENGL_PLATFORM set by the first Renderer unless already set

STUDY_YAW_DEG = 30.0
FRONTAL_YAW_DEG = 0.0
DEFAULT_SIZE = 768
MIN_SIZE, MAX_SIZE = 16, 4096
MAX_SUPERSAMPLE = 4
# Colours are sRGB; pyrender's shader works in linear light and gamma-encodes
# its output, so they are linearised before they reach it (passing sRGB values
# as linear is what made the first renders look washed out).
SKIN_RGB = (0.87, 0.74, 0.65)
SKIN_RGBA = SKIN_RGB + (1.0,)  # floats: pyrender divides integers by 255
BACKGROUND_RGB = (0.94, 0.94, 0.94)
FIELD_OF_VIEW_DEG = 25.0
FRAME_MARGIN = 1.08  # padding around the group's silhouette: a grown caricature is never cropped
ROUGHNESS = 0.65
EYE_ROUGHNESS = 0.3   # a moist eye has a tighter highlight than skin
# Fixed lights in camera coordinates: (direction towards the light, intensity).
# The key comes from the upper right-front, the side the 30 degree view turns
# the face to, so the front of the face is lit and the broad cheek falls into
# soft shade; a weak fill from the left keeps that cheek readable and a rim
# from above-behind lifts the forehead's outline off the background.
LIGHTS = (
    ((0.5, 0.6, 1.0), 3.2),
    ((-0.8, 0.1, 0.6), 0.7),
    ((0.0, 0.8, -0.6), 0.8),
)
AMBIENT = 0.03
_LIVE_RENDERERS = 0  # open renderers of this process (they share one EGL display)
SHEET_LABEL_HEIGHT = 18      # px of a contact sheet's column-label strip
SHEET_ROW_LABEL_WIDTH = 72   # px of its row-label strip


RENDER_STYLES = ("shaded", "sketch")
ALBEDO_STYLES = ("textured", "flat")   # per-identity texture (built-in faces) or one skin colour


@dataclass(frozen=True)
class RenderSettings:
    """Everything that decides an image besides the mesh and its framing.

    size : output width = height in pixels
    yaw : rotation about the vertical axis in degrees (+ turns the nose to the viewer's right)
    supersample : render ``supersample`` times larger and downsample (1 = pyrender's 4x MSAA only)
    background : sRGB floats of the background
    skin : sRGB floats of the material of untextured meshes
    cartoon : :class:`stimuli.cartoon.Cartoon` strengths (``Cartoon.off()`` to disable)
    style : "shaded" (the paper's look) or "sketch" (Obaid et al.'s strokes, stimuli.strokes and stimuli.feature_lines)
    albedo : "textured" (the built-in faces' per-identity textures, the paper's textured
        masks) or "flat" (one ``skin`` colour); meshes with their own colours keep them
    eyes : draw eyeballs behind the eye openings (generators.faces.eyes; not in the paper)
    """

    size: int = DEFAULT_SIZE
    yaw: float = STUDY_YAW_DEG
    supersample: int = 1
    background: tuple = BACKGROUND_RGB
    skin: tuple = SKIN_RGB
    cartoon: Cartoon = field(default_factory=Cartoon)
    style: str = "shaded"
    albedo: str = "textured"
    eyes: bool = False

    def __post_init__(self):
        from caristudy_common.errors import BadInput

        if self.albedo not in ALBEDO_STYLES:
            raise BadInput(f"albedo must be one of {', '.join(ALBEDO_STYLES)}, got {self.albedo!r}")
        if not isinstance(self.eyes, (bool, np.bool_)):
            raise BadInput(f"eyes must be true or false, got {self.eyes!r}")
        object.__setattr__(self, "eyes", bool(self.eyes))

        if self.style not in RENDER_STYLES:
            raise BadInput(f"render style must be one of {', '.join(RENDER_STYLES)}, got {self.style!r}")

        if not isinstance(self.size, (int, np.integer)) or not MIN_SIZE <= self.size <= MAX_SIZE:
            raise BadInput(f"image size must be an integer in [{MIN_SIZE}, {MAX_SIZE}] px, got {self.size!r}")
        if not isinstance(self.supersample, (int, np.integer)) or not 1 <= self.supersample <= MAX_SUPERSAMPLE:
            raise BadInput(f"supersample must be an integer in [1, {MAX_SUPERSAMPLE}], got {self.supersample!r}")
        if not np.isfinite(self.yaw) or abs(self.yaw) > 180:
            raise BadInput(f"yaw must be a number of degrees in [-180, 180], got {self.yaw!r}")
        for name in ("background", "skin"):
            value = getattr(self, name)
            if len(value) != 3 or not all(0.0 <= float(c) <= 1.0 for c in value):
                raise BadInput(f"{name} must be three numbers in [0, 1] (sRGB), got {value!r}")
            object.__setattr__(self, name, tuple(float(c) for c in value))
        object.__setattr__(self, "size", int(self.size))
        object.__setattr__(self, "supersample", int(self.supersample))
        object.__setattr__(self, "yaw", float(self.yaw))

    def with_(self, **changes) -> "RenderSettings":
        return replace(self, **changes)

    def as_dict(self) -> dict:
        """JSON-serialisable form (recorded in the manifest, part of the cache key)."""
        d = asdict(self)
        d["background"], d["skin"] = list(self.background), list(self.skin)
        return d


@dataclass(frozen=True)
class Framing:
    """Where the camera looks and from how far.

    centre : (3,) float, the point (before the yaw rotation) shown at the image centre
    radius : float, radius of the sphere around ``centre`` that holds the group
    distance : float or None, camera distance; None = fit the whole sphere, which
        keeps the group inside the frame at any yaw (turntables)
    """

    centre: tuple
    radius: float
    distance: float | None = None

    @classmethod
    def of(cls, *vertex_sets, yaw: float | None = None, yaws=None,
           margin: float = FRAME_MARGIN) -> "Framing":
        """Framing that shows every vertex of every set.

        Without ``yaw``/``yaws`` it fits the bounding sphere (safe for any view).
        With them it fits the group's silhouette tightly for those views: the
        camera distance is the smallest that keeps every projected vertex
        inside the frame with ``margin``, and the centre is moved so the
        silhouette is centred in the image.
        """
        pts = np.concatenate([np.asarray(v, float).reshape(-1, 3) for v in vertex_sets])
        if not len(pts) or not np.isfinite(pts).all():
            from caristudy_common.errors import BadInput
            raise BadInput("cannot frame an empty mesh or one with non-finite coordinates")
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        centre = (lo + hi) / 2.0
        radius = float(np.linalg.norm(pts - centre, axis=1).max())
        if yaw is None and yaws is None:
            return cls(tuple(float(c) for c in centre), radius)
        angles = [float(yaw)] if yaws is None else [float(a) for a in yaws]
        tan_half = np.tan(np.radians(FIELD_OF_VIEW_DEG) / 2.0) / margin
        first = yaw_matrix(angles[0])
        # The silhouette's centre depends on the camera distance (perspective)
        # and the distance on the centre: a few fixed-point rounds converge to
        # far under a pixel.  A sweep of several yaws keeps the vertical shift only.
        shift = np.zeros(2)
        for _ in range(4):
            c = centre + first.T @ np.array([shift[0], shift[1], 0.0])
            distance = _fit_distance(pts, c, angles, tan_half)
            p = (pts - c) @ first.T
            depth = distance - p[:, 2]
            u, v = p[:, 0] / depth, p[:, 1] / depth
            shift += distance * np.array([(u.min() + u.max()) / 2.0, (v.min() + v.max()) / 2.0])
            if len(angles) > 1:
                shift[0] = 0.0
        c = centre + first.T @ np.array([shift[0], shift[1], 0.0])
        distance = _fit_distance(pts, c, angles, tan_half)
        radius = float(np.linalg.norm(pts - c, axis=1).max())
        return cls(tuple(float(x) for x in c), radius, distance)

    def camera_distance(self) -> float:
        if self.distance is not None:
            return self.distance
        return self.radius * FRAME_MARGIN / np.sin(np.radians(FIELD_OF_VIEW_DEG) / 2.0)

    def as_dict(self) -> dict:
        return {"centre": [round(c, 9) for c in self.centre], "radius": round(self.radius, 9),
                "distance": None if self.distance is None else round(self.distance, 9)}


def _fit_distance(pts, centre, angles, tan_half) -> float:
    """Smallest camera distance that keeps every point inside the frame for every yaw."""
    need = 0.0
    for a in angles:
        p = (pts - centre) @ yaw_matrix(a).T
        need = max(need, float((p[:, 2] + np.maximum(np.abs(p[:, 0]), np.abs(p[:, 1])) / tan_half).max()))
    return need


def yaw_matrix(degrees: float) -> np.ndarray:
    """(3, 3) rotation about +y by ``degrees`` (positive turns +z towards +x)."""
    a = np.radians(degrees)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def srgb_to_linear(c):
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def render_camera(framing: Framing, yaw: float, size: int) -> Camera:
    """The pinhole camera of a ``size`` px render at ``yaw`` with ``framing``.

    It maps a mesh's model points to the image's pixels as :class:`Renderer`
    draws them (``Camera.project``: ``generators.camera.CONTINUOUS`` pixels).
    """
    return Camera.looking_at(framing.centre, yaw_matrix(yaw), framing.camera_distance(), size,
                             FIELD_OF_VIEW_DEG)


def _use_opengl_platform() -> None:
    """Pick Mesa's EGL for PyOpenGL before it is first imported (it reads the variable once)."""
    os.environ.setdefault("PYOPENGL_PLATFORM", OPENGL_PLATFORM)


class Renderer:
    """A reusable offscreen renderer (creating the GL context is the costly part).

    Parameters
    ----------
    size : int, output size in pixels (overrides ``settings.size`` when given)
    settings : RenderSettings, defaults to the study's
    """

    def __init__(self, size: int | None = None, settings: RenderSettings | None = None):
        _use_opengl_platform()
        import pyrender

        settings = settings or RenderSettings()
        if size is not None:
            settings = settings.with_(size=int(size))
        self.settings = settings
        self.size = settings.size
        self._pyrender = pyrender
        internal = settings.size * settings.supersample
        global _LIVE_RENDERERS
        self._renderer = pyrender.OffscreenRenderer(internal, internal)
        _LIVE_RENDERERS += 1
        self._scene = pyrender.Scene(bg_color=(0.0, 0.0, 0.0, 0.0), ambient_light=(AMBIENT,) * 3)
        fov = np.radians(FIELD_OF_VIEW_DEG)
        self._camera = self._scene.add(pyrender.PerspectiveCamera(yfov=fov, znear=0.01, zfar=100.0))
        for direction, intensity in LIGHTS:
            pose = np.eye(4)
            pose[:3, :3] = _look_rotation(np.asarray(direction, float))
            self._scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=intensity), pose=pose)

    def close(self):
        """Free the GL context (other renderers of this process keep working)."""
        global _LIVE_RENDERERS
        if self._renderer is None:
            return
        off, self._renderer = self._renderer, None
        _LIVE_RENDERERS -= 1
        platform = getattr(off, "_platform", None)
        if _LIVE_RENDERERS > 0 and hasattr(platform, "_egl_context"):
            # pyrender's delete() ends with eglTerminate, which kills every
            # context on the process's one EGL display: destroy only ours.
            from OpenGL.EGL import eglDestroyContext

            platform.make_current()
            off._renderer.delete()
            eglDestroyContext(platform._egl_display, platform._egl_context)
            # and keep its __del__ from running delete() (and eglTerminate) later
            off._renderer = off._platform = None
        else:
            off.delete()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def render(self, vertices, faces, *, yaw: float | None = None, framing: Framing | None = None,
               color=None, vertex_colors=None, texture=None, uv=None,
               cartoon: Cartoon | None = None, eyes: bool | None = None, iris=None) -> np.ndarray:
        """Render one mesh; returns a (size, size, 3) uint8 RGB image.

        Parameters
        ----------
        vertices : (n, 3), faces : (f, 3)
        yaw : degrees, default ``settings.yaw``
        framing : Framing of the group this mesh belongs to (default: this mesh alone, for ``yaw``)
        color : sRGB floats of an untextured mesh (default ``settings.skin``)
        vertex_colors : (n, 3) or (n, 4) sRGB albedo (uint8 or floats in [0, 1])
        texture, uv : (h, w, 3) sRGB albedo image and (n, 2) texture coordinates
        cartoon : Cartoon strengths, default ``settings.cartoon``
        eyes : draw eyeballs behind the eye openings (default ``settings.eyes``); the mask
            needs two eye openings and a mouth opening (``generators.faces.eyes``)
        iris : sRGB iris colour of the eyeballs (default dark brown)
        """
        pyrender = self._pyrender
        s = self.settings
        yaw = s.yaw if yaw is None else float(yaw)
        cartoon = s.cartoon if cartoon is None else cartoon
        vertices = np.asarray(vertices, dtype=np.float64)
        faces = np.asarray(faces, dtype=np.int64)
        framing = framing or Framing.of(vertices, yaw=yaw)
        rotated = (vertices - np.asarray(framing.centre)) @ yaw_matrix(yaw).T
        distance = framing.camera_distance()
        rgb = s.skin if color is None else tuple(float(c) for c in color[:3])

        colors_lin = None
        if vertex_colors is not None:
            vc = np.asarray(vertex_colors)
            vc = vc.astype(np.float64) / 255.0 if vc.dtype.kind in "ui" else vc.astype(np.float64)
            vc = cartoon_mod.blur_vertex_colors(vertices, faces, vc[:, :3], cartoon.blur)
            colors_lin = np.column_stack([srgb_to_linear(vc), np.ones(len(vc))]).astype(np.float32)
            rgb = (1.0, 1.0, 1.0)
        tex = None
        if texture is not None:
            if uv is None:
                from caristudy_common.errors import BadInput
                raise BadInput("a texture needs per-vertex uv coordinates")
            image = cartoon_mod.blur_texture(np.asarray(texture), vertices, faces, np.asarray(uv),
                                             cartoon.blur)
            tex = pyrender.Texture(source=image, source_channels="RGB")
            rgb = (1.0, 1.0, 1.0)
        material = pyrender.MetallicRoughnessMaterial(
            baseColorFactor=tuple(float(c) for c in srgb_to_linear(rgb)) + (1.0,),
            metallicFactor=0.0, roughnessFactor=ROUGHNESS, doubleSided=True,
            baseColorTexture=tex)
        primitive = pyrender.Primitive(
            positions=rotated.astype(np.float32),
            normals=vertex_normals(rotated, faces).astype(np.float32),
            indices=faces.astype(np.uint32), color_0=colors_lin,
            texcoord_0=None if tex is None else np.asarray(uv, np.float32),
            material=material, mode=pyrender.constants.GLTF.TRIANGLES)
        pose = np.eye(4)
        pose[2, 3] = distance
        self._scene.set_pose(self._camera, pose)
        self._camera.camera.znear = max(distance - framing.radius * 4.0, distance / 100.0)
        self._camera.camera.zfar = distance + framing.radius * 4.0
        primitives = [primitive]
        if s.eyes if eyes is None else eyes:
            primitives.append(self._eyeball_primitive(vertices, faces, framing, yaw, iris))
        node = self._scene.add(pyrender.Mesh(primitives))
        try:
            color_img, _ = self._renderer.render(self._scene, flags=pyrender.RenderFlags.RGBA)
        finally:
            self._scene.remove_node(node)
        return _finish(color_img, s, cartoon)


    def _eyeball_primitive(self, vertices, faces, framing, yaw, iris):
        from generators.faces.eyes import DARK_IRIS, eyeballs

        pyrender = self._pyrender
        ev, ef, ec = eyeballs(vertices, faces, iris=DARK_IRIS if iris is None else iris)
        rotated = (ev - np.asarray(framing.centre)) @ yaw_matrix(yaw).T
        colors = np.column_stack([srgb_to_linear(ec), np.ones(len(ec))]).astype(np.float32)
        material = pyrender.MetallicRoughnessMaterial(
            baseColorFactor=(1.0, 1.0, 1.0, 1.0), metallicFactor=0.0, roughnessFactor=EYE_ROUGHNESS)
        return pyrender.Primitive(
            positions=rotated.astype(np.float32), normals=vertex_normals(rotated, ef).astype(np.float32),
            indices=ef.astype(np.uint32), color_0=colors, material=material,
            mode=pyrender.constants.GLTF.TRIANGLES)


def _finish(rgba: np.ndarray, settings: RenderSettings, cartoon: Cartoon) -> np.ndarray:
    """Downsample, cartoonize the face and composite it over the background.

    The scene is cleared to transparent black, so the resolved pixels are the
    face colour premultiplied by its (antialiased) coverage: the contrast step
    acts on the face alone and edges blend into the background cleanly.  Only
    covered pixels are processed, in 8 bits with a lookup table for the tone
    curve (this is the per-image hot path).
    """
    n, k = settings.size, settings.supersample
    if k > 1:
        rgba = np.rint(rgba.reshape(n, k, n, k, 4).mean(axis=(1, 3), dtype=np.float32)).astype(np.uint8)
    background = np.asarray(settings.background, np.float32) * 255.0
    out = np.empty((n, n, 3), np.uint8)
    out[:] = np.rint(background).astype(np.uint8)
    alpha8 = rgba[..., 3]
    covered = alpha8 > 0
    px = rgba[covered]
    alpha = px[:, 3].astype(np.float32) / 255.0
    face = px[:, :3]
    edge = alpha < 1.0
    if edge.any():  # un-premultiply the antialiased rim
        face = face.copy()
        face[edge] = np.clip(np.rint(face[edge] / alpha[edge, None]), 0, 255).astype(np.uint8)
    if cartoon.contrast > 0:
        face = cartoon_mod.contrast_lut(face, cartoon.contrast, weight=alpha)
    else:
        face = face.astype(np.float32)
    face[edge] = face[edge] * alpha[edge, None] + background * (1.0 - alpha[edge, None])
    out[covered] = np.rint(np.clip(face, 0.0, 255.0)).astype(np.uint8)
    return out


def _look_rotation(direction_to_light: np.ndarray) -> np.ndarray:
    """Rotation whose -z axis points from the light towards the origin."""
    z = direction_to_light / np.linalg.norm(direction_to_light)
    up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.99 else np.array([0.0, 0.0, 1.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def contact_sheet(images, labels=None, columns: int | None = None, cell: int = 256, *,
                  row_labels=None, column_labels=None):
    """Tile images (H, W, 3 uint8) into one PIL image, each with an optional label.

    A ``None`` image leaves a red-framed gap (a stimulus that was not produced).
    ``column_labels`` head the columns (a strip above the first row) and
    ``row_labels`` name the rows (a strip left of the first column).
    """
    from PIL import Image, ImageDraw

    images = list(images)
    columns = columns or min(len(images), 6)
    rows = int(np.ceil(len(images) / columns))
    label_h = 18 if labels else 0
    top = SHEET_LABEL_HEIGHT if column_labels else 0
    left = SHEET_ROW_LABEL_WIDTH if row_labels else 0
    background = tuple(int(round(c * 255)) for c in BACKGROUND_RGB)
    sheet = Image.new("RGB", (left + columns * cell, top + rows * (cell + label_h)), "white")
    draw = ImageDraw.Draw(sheet)
    for c, text in enumerate(column_labels or ()):
        draw.text((left + c * cell + 4, 2), str(text), fill="black")
    for r, text in enumerate(row_labels or ()):
        draw.text((4, top + r * (cell + label_h) + label_h + cell // 2 - 6), str(text), fill="black")
    for i, img in enumerate(images):
        r, c = divmod(i, columns)
        x, y = left + c * cell, top + r * (cell + label_h)
        if img is None:
            draw.rectangle([x + 2, y + label_h + 2, x + cell - 3, y + label_h + cell - 3],
                           fill=background, outline=(200, 60, 60))
        else:
            tile = Image.fromarray(np.asarray(img)).resize((cell, cell), Image.LANCZOS)
            sheet.paste(tile, (x, y + label_h))
        if labels:
            draw.text((x + 4, y + 2), str(labels[i]), fill="black")
    return sheet
