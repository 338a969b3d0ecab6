"""MatterSim's 36 discretised views of a viewpoint, rendered from its skybox on the CPU.

Written from a reading of MatterSim (``src/lib/NavGraph.cpp``: the six faces of
``<viewpoint>_skybox_small.jpg`` bound as cube-map faces, the pose's rotation as the
cube's model matrix; ``src/lib/MatterSim.cpp``: the camera's view matrix, a
``glm::perspective`` projection and ``glReadPixels``) and OpenGL's cube-map lookup.
For every output pixel the camera ray is taken into the cube's frame, the face and
texel it hits are found as OpenGL finds them, and the colour is read bilinearly
within that face (``GL_LINEAR``, ``GL_CLAMP_TO_EDGE``).

The rays of a view are an outer sum of a per-row and a per-column term (the camera
plane is flat), so a viewpoint's pose turns six short vectors, not every pixel's ray;
the pixels are then rendered in blocks of rows with a handful of numpy passes each.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

WIDTH, HEIGHT, VFOV = 640, 480, math.radians(60)  # MapGPT's camera (vln/env.py)
VIEWS = 36
BLOCK = 32768  # about this many pixels rendered at a time
# face order in a skybox strip (and of the six full-size _skybox<i>_sami.jpg files), as
# NavGraph.cpp binds them: +Y, +Z, +X, -Z, -X, -Y (strip index -> GL face)
STRIP_FACES = ("+y", "+z", "+x", "-z", "-x", "-y")


def view_pose(index: int) -> tuple[float, float]:
    """(heading, elevation) in radians of discretised view 0..35: headings 0, 30, ..., 330
    degrees in each of the rows at elevation -30, 0, +30."""
    if not 0 <= index < VIEWS:
        raise ValueError(f"view index {index} is not in 0..35")
    return (index % 12) * math.pi / 6, (index // 12 - 1) * math.pi / 6


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def view_matrix(heading: float, elevation: float) -> np.ndarray:
    """MatterSim's View (rotation part): rotate -90 degrees about x (the OpenGL camera,
    looking down -z, now looks down +y), plus the elevation; then about z by pi plus the
    heading."""
    return _rot_x(-math.pi / 2 + elevation) @ _rot_z(math.pi + heading)


def cube_lookup(directions: np.ndarray, face_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """OpenGL's cube-map selection for directions ``(3, ...)`` (x, y, z planes) in the
    cube's frame: the face (its strip index), and the texel coordinates (column, row;
    0.5 is the centre of the first texel) within the face image as stored (row 0 first)."""
    x, y, z = directions
    ax, ay, az = np.abs(x), np.abs(y), np.abs(z)
    use_x = (ax >= ay) & (ax >= az)
    use_y = ~use_x & (ay >= az)
    # the table of the OpenGL specification: major axis -> face, sc, tc
    #   +x: -z, -y   -x: +z, -y   +y: +x, +z   -y: +x, -z   +z: +x, -y   -z: -x, -y
    # divided by the major axis' magnitude the signs fold: x major: (-z/x, -y/|x|),
    # y major: (x/|y|, z/y), z major: (x/z, -y/|z|)
    major = np.where(use_x, x, np.where(use_y, y, z))
    inverse = 1 / major
    magnitude = np.abs(inverse)
    s = np.where(use_x, -z, x) * np.where(use_y, magnitude, inverse)
    t = np.where(use_y, z, -y) * np.where(use_y, inverse, magnitude)
    positive = major > 0
    face = np.where(use_x, np.where(positive, 2, 4), np.where(use_y, np.where(positive, 0, 5), np.where(positive, 1, 3)))
    half = face_size / 2
    return face.astype(np.int8), (s + 1) * half, (t + 1) * half


@dataclass(frozen=True)
class ViewCamera:
    """MatterSim's camera: image size and vertical field of view."""

    width: int = WIDTH
    height: int = HEIGHT
    vfov: float = VFOV

    def ray_terms(self, index: int, rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The rays of view ``index`` in the cube's frame as an outer sum: the ray
        through pixel (row, col) is ``rows[:, row] + columns[:, col]`` (both float32,
        ``(3, height)`` and ``(3, width)``). Row 0 is the framebuffer's bottom row:
        ``glReadPixels`` fills the image from the bottom up.

        The camera-space ray is (x_col, y_row, -1); camera = View * world and world =
        R * cube, so cube = (View R)^T camera, linear in x_col and y_row."""
        tan = math.tan(self.vfov / 2)
        x = (2 * (np.arange(self.width) + 0.5) / self.width - 1) * tan * self.width / self.height
        y = (2 * (np.arange(self.height) + 0.5) / self.height - 1) * tan
        turn = view_matrix(*view_pose(index)) @ np.asarray(rotation, dtype=np.float64)
        columns = turn[0][:, None] * x[None, :]
        rows = turn[1][:, None] * y[None, :] - turn[2][:, None]
        return rows.astype(np.float32), columns.astype(np.float32)


class SkyboxRenderer:
    """Renders the discretised views of any viewpoint from its skybox."""

    def __init__(self, camera: ViewCamera = ViewCamera()):
        self.camera = camera

    def render(self, faces: np.ndarray, rotation: np.ndarray, views=range(VIEWS)) -> dict[int, np.ndarray]:
        """``faces``: the six face images ``(6, size, size, channels)`` in strip order;
        ``rotation``: the viewpoint pose's 3x3 rotation (the cube's model matrix). Returns
        ``{view index: (height, width, channels)}`` (uint8 for uint8 faces); row 0 is the
        image's first row as MatterSim writes it."""
        size = faces.shape[1]
        texels = FaceTexels.of(faces)
        height, width = self.camera.height, self.camera.width
        step = max(1, BLOCK // width)  # rows at a time: temporaries that stay in the cache run a third faster
        out = {}
        for index in views:
            rows, columns = self.camera.ray_terms(index, rotation)
            image = np.empty((height, width, faces.shape[-1]), dtype=faces.dtype)
            for top in range(0, height, step):
                block = rows[:, top:top + step, None] + columns[:, None, :]
                face, u, v = cube_lookup(block.reshape(3, -1), size)
                image[top:top + step] = texels.sample(face, u, v).reshape(-1, width, faces.shape[-1])
            out[index] = image
        return out


@dataclass(frozen=True)
class FaceTexels:
    """The six faces as one flat plane per channel, each face padded by a copy of its
    edge texels, so that GL_LINEAR with GL_CLAMP_TO_EDGE is four plain gathers."""

    planes: np.ndarray  # (channels, 6 * (size + 2) ** 2), the faces' own type
    size: int
    dtype: np.dtype

    @classmethod
    def of(cls, faces: np.ndarray) -> "FaceTexels":
        padded = np.pad(faces, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="edge")
        # uint8 texels stay uint8: the gathers miss the cache, and four times fewer bytes miss less
        planes = np.ascontiguousarray(np.moveaxis(padded, -1, 0).reshape(faces.shape[-1], -1))
        return cls(planes, faces.shape[1], faces.dtype)

    @property
    def work_type(self) -> np.dtype:
        return np.dtype(np.float32) if self.dtype == np.uint8 else self.dtype

    def sample(self, face: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Colours ``(pixels, channels)`` at texel coordinates (u, v) of ``face``; uint8
        faces give uint8 colours (rounded), float faces float ones."""
        stride = self.size + 2
        # padded coordinates less the half texel: u in [0, size] -> x in [0.5, size + 0.5]
        x = np.add(u, 0.5, dtype=self.work_type)
        y = np.add(v, 0.5, dtype=self.work_type)
        x0, y0 = np.floor(x), np.floor(y)
        fx, fy = x - x0, y - y0  # in the planes' float type (a float minus an int array would be float64)
        y0 *= stride
        y0 += x0
        top_left = face.astype(np.intp)
        top_left *= stride * stride
        top_left += y0.astype(np.intp)  # exact: texel indices stay far below 2 ** 24
        taps = (top_left, top_left + 1, top_left + stride, top_left + stride + 1)
        gx, gy = 1 - fx, 1 - fy
        weights = (gx * gy, fx * gy, gx * fy, fx * fy)
        colour = np.empty((top_left.size, len(self.planes)), dtype=self.dtype)
        for channel, plane in enumerate(self.planes):
            acc = plane.take(taps[0]) * weights[0]
            for index, weight in zip(taps[1:], weights[1:]):
                acc += plane.take(index) * weight
            if self.dtype == np.uint8:
                acc += 0.5  # a convex mix of 0..255 stays in range: +0.5 and truncation round it
            colour[:, channel] = acc
        return colour


def split_strip(strip: np.ndarray) -> np.ndarray:
    """A ``_skybox_small.jpg`` strip (six square faces side by side) as ``(6, size, size, c)``."""
    height, width = strip.shape[:2]
    if width != 6 * height:
        raise ValueError(f"a skybox strip is six square faces side by side; this one is {width}x{height}")
    return np.stack([strip[:, i * height:(i + 1) * height] for i in range(6)])
