"""The 36 views rendered from a skybox against MatterSim's camera, derived here
independently with its 4x4 matrices (glm::perspective, the view and model matrices
of MatterSim.cpp) and the inverse of OpenGL's cube-map table."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapgpt_local.observe import skybox

N = 512  # face size of the synthetic skybox (as _skybox_small.jpg: a texel is 0.18 degrees)


def face_direction(face: str, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The direction OpenGL samples at texture coordinates (s, t) of a cube face."""
    sc, tc = 2 * s - 1, 2 * t - 1
    one = np.ones_like(sc)
    return {
        "+x": (one, -tc, -sc), "-x": (-one, -tc, sc),
        "+y": (sc, one, tc), "-y": (sc, -one, -tc),
        "+z": (sc, -tc, one), "-z": (-sc, -tc, -one),
    }[face]


def direction_skybox() -> np.ndarray:
    """Six float faces in strip order whose every texel holds its own unit direction."""
    centres = (np.arange(N) + 0.5) / N
    s, t = np.meshgrid(centres, centres)  # s along columns, t along rows
    faces = []
    for name in skybox.STRIP_FACES:
        d = np.stack(face_direction(name, s, t), axis=-1)
        faces.append(d / np.linalg.norm(d, axis=-1, keepdims=True))
    return np.stack(faces).astype(np.float64)


def glm_rotate(angle: float, axis) -> np.ndarray:
    x, y, z = axis
    c, s = math.cos(angle), math.sin(angle)
    r = np.array([[c + x * x * (1 - c), x * y * (1 - c) - z * s, x * z * (1 - c) + y * s],
                  [y * x * (1 - c) + z * s, c + y * y * (1 - c), y * z * (1 - c) - x * s],
                  [z * x * (1 - c) - y * s, z * y * (1 - c) + x * s, c + z * z * (1 - c)]])
    m = np.eye(4)
    m[:3, :3] = r
    return m


def glm_perspective(fovy: float, aspect: float, near: float = 0.1, far: float = 100.0) -> np.ndarray:
    f = 1 / math.tan(fovy / 2)
    return np.array([[f / aspect, 0, 0, 0], [0, f, 0, 0],
                     [0, 0, (far + near) / (near - far), 2 * far * near / (near - far)], [0, 0, -1, 0]])


def mattersim_direction(heading, elevation, pose_rotation, col, row, width=640, height=480, vfov=math.radians(60)):
    """The cube-frame direction of output pixel (col, row): row 0 is the framebuffer's
    bottom row (glReadPixels), through Projection * View * Model of MatterSim.cpp."""
    model = np.eye(4)
    model[:3, :3] = pose_rotation
    model = model @ np.diag([10, 10, 10, 1])
    rotate_x = glm_rotate(-math.pi / 2 + elevation, (1, 0, 0))
    view = rotate_x @ glm_rotate(math.pi + heading, (0, 0, 1))
    clip_to_model = np.linalg.inv(glm_perspective(vfov, width / height) @ view @ model)
    ndc = np.array([2 * (col + 0.5) / width - 1, 2 * (row + 0.5) / height - 1, 0.5, 1.0])
    point = clip_to_model @ ndc
    d = point[:3] / point[3]
    return d / np.linalg.norm(d)


def random_rotation(seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q @ np.diag(np.sign(np.diag(r)))
    return q if np.linalg.det(q) > 0 else -q


@pytest.mark.parametrize("seed", [0, 1])
def test_every_view_sees_what_mattersims_camera_sees(seed):
    faces = direction_skybox()
    rotation = np.eye(3) if seed == 0 else random_rotation(seed)
    renderer = skybox.SkyboxRenderer()
    views = renderer.render(faces, rotation)
    assert sorted(views) == list(range(36))
    pixel = math.radians(60) / 480  # angle across one output pixel
    points = [(319.5, 239.5), (0, 0), (639, 0), (0, 479), (639, 479), (319.5, 0), (319.5, 479), (0, 239.5), (639, 239.5)]
    worst = 0.0
    for index, image in views.items():
        assert image.shape == (480, 640, 3)
        heading, elevation = skybox.view_pose(index)
        for col, row in points:
            c, r = int(col), int(row)
            got = image[r, c] / np.linalg.norm(image[r, c])
            want = mattersim_direction(heading, elevation, rotation, c, r)
            worst = max(worst, math.acos(min(1.0, float(got @ want))))
    assert worst < pixel, f"{math.degrees(worst):.4f} degrees off"


def test_view_poses_and_the_camera_of_the_reference():
    assert skybox.view_pose(0) == (0.0, -math.pi / 6)
    assert skybox.view_pose(13) == (math.pi / 6, 0.0)
    assert skybox.view_pose(35) == pytest.approx((11 * math.pi / 6, math.pi / 6))
    with pytest.raises(ValueError):
        skybox.view_pose(36)
    # at heading 0 and elevation 0 the centre of the view looks along the cube's -y (MatterSim's "pi +" turn)
    d = mattersim_direction(0.0, 0.0, np.eye(3), 320, 240)
    assert d @ np.array([0, -1, 0]) > 0.999


def test_a_uint8_strip_renders_to_uint8_views_and_a_bad_strip_is_named():
    rng = np.random.default_rng(0)
    strip = rng.integers(0, 256, size=(32, 6 * 32, 3), dtype=np.uint8)
    faces = skybox.split_strip(strip)
    assert faces.shape == (6, 32, 32, 3) and (faces[2] == strip[:, 64:96]).all()
    image = skybox.SkyboxRenderer(skybox.ViewCamera(64, 48)).render(faces, np.eye(3), views=[13])[13]
    assert image.dtype == np.uint8 and image.shape == (48, 64, 3)
    with pytest.raises(ValueError, match="six square faces"):
        skybox.split_strip(strip[:, :100])


def test_a_skybox_made_from_a_rendered_view_renders_that_view_again():
    """Project one rendered view back onto the cube (each texel takes the view's colour
    where the camera sees it), render the view from that skybox: the same picture."""
    size, width, height, vfov = 256, 160, 120, math.radians(60)
    rotation = random_rotation(3)
    faces = direction_skybox()[:, ::2, ::2]  # 256-texel faces
    smooth = np.stack([np.sin(3 * faces[..., 0]) + faces[..., 1], np.cos(2 * faces[..., 2]), faces[..., 0] * faces[..., 1]], -1)
    renderer = skybox.SkyboxRenderer(skybox.ViewCamera(width, height, vfov))
    view = renderer.render(smooth, rotation, views=[14])[14]
    heading, elevation = skybox.view_pose(14)
    camera = glm_rotate(-math.pi / 2 + elevation, (1, 0, 0))[:3, :3] @ glm_rotate(math.pi + heading, (0, 0, 1))[:3, :3] @ rotation
    rebuilt = np.zeros_like(smooth)
    centres = (np.arange(size) + 0.5) / size
    s, t = np.meshgrid(centres, centres)
    tan = math.tan(vfov / 2)
    for f, name in enumerate(skybox.STRIP_FACES):
        d = np.stack(face_direction(name, s, t), axis=-1) @ camera.T  # the texel's direction in camera space
        ahead = d[..., 2] < 0
        col = (d[..., 0] / -d[..., 2] / (tan * width / height) + 1) / 2 * width - 0.5
        row = (d[..., 1] / -d[..., 2] / tan + 1) / 2 * height - 0.5
        seen = ahead & (col >= 0) & (col <= width - 1) & (row >= 0) & (row <= height - 1)
        c0, r0 = np.floor(col[seen]).astype(int), np.floor(row[seen]).astype(int)
        c1, r1 = np.minimum(c0 + 1, width - 1), np.minimum(r0 + 1, height - 1)
        fc, fr = (col[seen] - c0)[:, None], (row[seen] - r0)[:, None]
        rebuilt[f][seen] = ((view[r0, c0] * (1 - fc) + view[r0, c1] * fc) * (1 - fr)
                            + (view[r1, c0] * (1 - fc) + view[r1, c1] * fc) * fr)
    again = renderer.render(rebuilt, rotation, views=[14])[14]
    inner = (slice(4, height - 4), slice(4, width - 4))  # the border texels mix in what the view did not see
    assert np.abs(again[inner] - view[inner]).max() < 0.05
    assert np.abs(view[inner]).max() > 0.5  # the picture is not flat


def test_uint8_faces_render_the_float_picture_rounded():
    """The uint8 path (uint8 texel planes, float32 weights, rounding by truncation of
    +0.5) gives the float path's picture to within one level, rotated pose, every view row."""
    rng = np.random.default_rng(5)
    faces = rng.integers(0, 256, size=(6, 64, 64, 3), dtype=np.uint8)
    renderer = skybox.SkyboxRenderer(skybox.ViewCamera(80, 60))
    rotation = random_rotation(7)
    views = [0, 5, 13, 22, 30, 35]
    exact = renderer.render(faces.astype(np.float64), rotation, views=views)
    fast = renderer.render(faces, rotation, views=views)
    for index in views:
        assert fast[index].dtype == np.uint8
        difference = fast[index].astype(int) - np.rint(exact[index])
        assert np.abs(difference).max() <= 1
        assert (difference != 0).mean() < 0.01  # rounded, not truncated: float32 against float64 only
    assert len({fast[i].tobytes() for i in views}) == len(views)  # the views differ
