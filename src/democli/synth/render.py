"""Cheap camera views of the tabletop: a textured table, the object, the gripper.

Each view maps normalised pixel coordinates affinely onto a plane of the scene (the table,
or the object's top), so a shape is painted by evaluating two affine functions over the
small window of pixels it can cover, then colouring a label map through a palette. The
per-frame sensor noise comes from a small bank. Together this keeps an episode's two
views to a few tens of milliseconds.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

SIZE = 96
TABLE_COLOURS = {"table_a": (152, 112, 74), "table_b": (128, 130, 134), "table_c": (206, 204, 196)}
MAT_COLOURS = {"table_a": (92, 120, 84), "table_b": (70, 72, 90), "table_c": (170, 150, 120)}
OBJECT_COLOURS = {
    "mug_1": (196, 44, 38),
    "mug_2": (150, 30, 62),
    "mug_3": (222, 118, 40),
    "block_1": (40, 80, 200),
    "block_2": (30, 150, 210),
    "block_3": (92, 60, 182),
    "bottle_1": (40, 160, 70),
    "bottle_2": (22, 110, 60),
    "bottle_3": (140, 190, 60),
}
GRIPPER_COLOUR = (46, 46, 52)

# Colours stay inside [_LOW, _HIGH] so the noise can be added in uint8 without wrapping.
_NOISE = 6
_LOW, _HIGH = _NOISE + 1, 255 - _NOISE - 1
_BODY, _SHADE, _HANDLE, _CAP, _GRIP, _FINGER = range(1, 7)

# The table texture covers everything either camera can see, at 2 mm per texel.
_TEX_RES = 0.002
_TEX_X0, _TEX_Y0, _TEX_N = -0.05, -0.55, 550
_NORM = np.linspace(-1.0, 1.0, SIZE, dtype=np.float32)
# External camera: fixed, looking down on the workspace; x = 0.46 - 0.26·row, y = 0.28·col.
_EXT_CX, _EXT_HX, _EXT_HY = 0.46, 0.26, 0.28
_CAMERA_HEIGHT = 1.2  # m above the table; nearer things look larger
# Wrist camera: straight down from just above the fingertips, turning with the hand.
_WRIST_UP = 0.16  # m
_WRIST_FOV = 0.6  # half-width of the view per metre of depth


@lru_cache(maxsize=None)
def _table(env: str) -> np.ndarray:
    """A fixed texture per table: wood grain, mottled laminate, or a gridded mat.

    Only features a few pixels wide or wider: finer detail aliases at the cameras'
    resolution into pixel noise, which looks wrong and makes the frames slow to compress.
    """
    xs = _TEX_X0 + _TEX_RES * np.arange(_TEX_N)
    ys = _TEX_Y0 + _TEX_RES * np.arange(_TEX_N)
    x, y = np.meshgrid(xs, ys, indexing="ij")
    colour = np.array(TABLE_COLOURS[env], dtype=np.float64)
    if env == "table_a":
        shade = 10.0 * np.sin(60.0 * y + 4.0 * np.sin(7.0 * x)) + 5.0 * np.sin(23.0 * y + 2.0 * x)
    elif env == "table_b":
        waves = np.random.default_rng(1234).uniform(-1.0, 1.0, (6, 4)) * [30.0, 30.0, 3.1, 4.0]
        shade = sum(a * np.sin(fx * x + fy * y + phase) for fx, fy, phase, a in waves)
    else:
        line = 0.002
        grid = (np.abs((x + 1.0) % 0.05 - 0.025) < line) | (np.abs((y + 1.0) % 0.05 - 0.025) < line)
        shade = -28.0 * grid + 2.0 * np.sin(5.0 * x + 3.0 * y)
    return np.clip(colour[None, None, :] + shade[..., None], _LOW, _HIGH).astype(np.uint8)


def _scene_texture(env: str, target_xy: np.ndarray, gain: float) -> np.ndarray:
    """This episode's table, with its place mat, under its light; flattened to texels."""
    tex = _table(env).copy()
    i, j = int((target_xy[0] - _TEX_X0) / _TEX_RES), int((target_xy[1] - _TEX_Y0) / _TEX_RES)
    half = int(0.045 / _TEX_RES)
    tex[i - half : i + half, j - half : j + half] = MAT_COLOURS[env]
    light = np.clip(np.arange(256) * gain, _LOW, _HIGH).astype(np.uint8)
    return np.take(light, tex.reshape(-1, 3))


def _palette(object_id: str, gain: float) -> np.ndarray:
    body = np.asarray(OBJECT_COLOURS[object_id], dtype=np.float64)
    grip = np.asarray(GRIPPER_COLOUR, dtype=np.float64)
    colours = np.zeros((7, 3))
    colours[_BODY], colours[_SHADE], colours[_HANDLE] = body, body * 0.6, body * 0.85
    colours[_CAP] = body * 0.5 + 120.0
    colours[_GRIP], colours[_FINGER] = grip, grip * 0.7
    return np.clip(colours * gain, _LOW, _HIGH).astype(np.uint8)


def _rot(angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def _external_map(centre: np.ndarray, heading: np.ndarray, height: np.ndarray):
    """Affine map (P, p): normalised pixel → coordinates in a shape's own frame, seen by the
    external camera, for a shape at ``centre`` (T, 2) turned by ``heading`` at ``height``."""
    zoom = 1.0 - height / _CAMERA_HEIGHT
    back = np.swapaxes(_rot(heading), -1, -2)
    scale = np.zeros((len(zoom), 2, 2))
    scale[:, 0, 0], scale[:, 1, 1] = -_EXT_HX * zoom, _EXT_HY * zoom
    offset = np.stack([_EXT_CX - centre[:, 0], -centre[:, 1]], -1) * zoom[:, None]
    return back @ scale, np.einsum("tij,tj->ti", back, offset)


def _wrist_map(cam: np.ndarray, yaw: np.ndarray, depth: np.ndarray, centre: np.ndarray, heading: np.ndarray):
    """The same for the wrist camera at ``cam`` (T, 2), looking at a plane ``depth`` below."""
    half = _WRIST_FOV * np.maximum(depth, 0.02)
    back = np.swapaxes(_rot(heading), -1, -2)
    return half[:, None, None] * _rot(yaw - heading), np.einsum("tij,tj->ti", back, cam - centre)


def _paint(labels: np.ndarray, P: np.ndarray, p: np.ndarray, reach: float, draw) -> None:
    """Call ``draw(k, sub, u, v)`` on frame k's window of pixels within ``reach`` of the shape."""
    det = P[:, 0, 0] * P[:, 1, 1] - P[:, 0, 1] * P[:, 1, 0]
    Q = (
        np.stack([np.stack([P[:, 1, 1], -P[:, 0, 1]], -1), np.stack([-P[:, 1, 0], P[:, 0, 0]], -1)], -2)
        / det[:, None, None]
    )
    centre = -np.einsum("tij,tj->ti", Q, p)
    spread = reach * np.abs(Q).sum(axis=2)
    to_px = (SIZE - 1) / 2.0
    lo = np.floor((centre - spread + 1.0) * to_px).astype(int).clip(0, SIZE)
    hi = (np.ceil((centre + spread + 1.0) * to_px).astype(int) + 1).clip(0, SIZE)
    for k, (r0, c0, r1, c1) in enumerate(np.concatenate([lo, hi], axis=1).tolist()):
        if r1 <= r0 or c1 <= c0:
            continue
        rows, cols = _NORM[r0:r1, None], _NORM[None, c0:c1]
        (a, b), (c, d) = P[k].tolist()
        u = a * rows + b * cols + p[k, 0]
        v = c * rows + d * cols + p[k, 1]
        draw(k, labels[k, r0:r1, c0:c1], u, v)


def _object_drawer(shape: str, r: float):
    if shape == "block":

        def draw(_k, sub, u, v):
            au, av = np.abs(u), np.abs(v)
            sub[(au < r) & (av < r)] = _SHADE
            sub[(au < 0.8 * r) & (av < 0.8 * r)] = _BODY

        return draw, 1.0 * r
    if shape == "mug":

        def draw(_k, sub, u, v):
            d2 = u * u + v * v
            sub[(u - 1.15 * r) ** 2 + v * v < (0.35 * r) ** 2] = _HANDLE
            sub[d2 < r * r] = _BODY
            sub[d2 < (0.75 * r) ** 2] = _SHADE

        return draw, 1.5 * r

    def draw(_k, sub, u, v):
        d2 = u * u + v * v
        sub[d2 < r * r] = _BODY
        sub[d2 < (0.42 * r) ** 2] = _CAP

    return draw, r


def render(
    rng: np.random.Generator,
    *,
    env: str,
    object_id: str,
    shape: str,
    radius: float,
    height: float,
    ee: np.ndarray,
    yaw: np.ndarray,
    opening: np.ndarray,
    obj: np.ndarray,
    obj_yaw: np.ndarray,
    target_xy: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """(wrist, external) uint8 stacks (T, 96, 96, 3).

    ``ee`` (T, 3) and ``yaw`` are the gripper's true pose, ``opening`` in [0, 1] its fingers,
    ``obj`` (T, 3) the object's base position and ``obj_yaw`` (T,) its heading.
    """
    frames = len(ee)
    gain = rng.uniform(0.92, 1.08)
    texture = _scene_texture(env, target_xy, gain)
    palette = _palette(object_id, gain)
    top = obj[:, 2] + height
    draw_object, reach = _object_drawer(shape, radius)

    # External view.
    labels = np.zeros((frames, SIZE, SIZE), np.uint8)
    P, p = _external_map(obj[:, :2], obj_yaw, top)
    _paint(labels, P, p, reach, draw_object)
    spread = 0.012 + 0.03 * opening
    P, p = _external_map(ee[:, :2], yaw, ee[:, 2])
    fingers = spread.tolist()

    def draw_gripper(k, sub, u, v):
        w = fingers[k]
        sub[u * u + v * v < 0.016**2] = _GRIP
        for side in (-w, w):
            sub[u * u + (v - side) ** 2 < 0.008**2] = _FINGER

    _paint(labels, P, p, 0.016 + 0.045, draw_gripper)
    i = ((_EXT_CX - _EXT_HX * _NORM - _TEX_X0) / _TEX_RES).astype(np.int64)
    j = ((_EXT_HY * _NORM - _TEX_Y0) / _TEX_RES).astype(np.int64)
    lut = np.concatenate([texture, palette])
    external = _compose(lut, i[:, None] * _TEX_N + j[None, :], labels)

    # Wrist view: the table and the object's top lie at different depths below the camera.
    cam_z = ee[:, 2] + _WRIST_UP
    labels = np.zeros((frames, SIZE, SIZE), np.uint8)
    P, p = _wrist_map(ee[:, :2], yaw, cam_z - top, obj[:, :2], obj_yaw)
    _paint(labels, P, p, reach, draw_object)
    gap = (10.0 + 26.0 * opening)[:, None, None]
    cols = np.arange(SIZE, dtype=np.float32)[None, None, :]
    finger = (np.arange(SIZE)[None, :, None] >= 72) & (np.abs(np.abs(cols - 47.5) - gap - 5.0) < 5.0)
    labels[finger] = _GRIP
    half = (_WRIST_FOV * cam_z / _TEX_RES).astype(np.float32)
    c, s = (np.cos(yaw) * half).astype(np.float32), (np.sin(yaw) * half).astype(np.float32)
    i0 = ((ee[:, 0] - _TEX_X0) / _TEX_RES).astype(np.float32)
    j0 = ((ee[:, 1] - _TEX_Y0) / _TEX_RES).astype(np.float32)
    un, vn = _NORM[None, :, None], _NORM[None, None, :]
    ti = (i0[:, None, None] + c[:, None, None] * un) - s[:, None, None] * vn
    tj = (j0[:, None, None] + s[:, None, None] * un) + c[:, None, None] * vn
    index = np.clip(ti.astype(np.int32), 0, _TEX_N - 1) * _TEX_N + np.clip(tj.astype(np.int32), 0, _TEX_N - 1)
    wrist = _compose(lut, index, labels)

    return _noisy(rng, wrist), _noisy(rng, external)


def _compose(lut: np.ndarray, table_index: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """One gather from the table texels with the palette appended after them."""
    index = np.where(labels > 0, labels.astype(np.int32) + _TEX_N * _TEX_N, table_index)
    return np.take(lut, index, axis=0)


def _noisy(rng: np.random.Generator, images: np.ndarray) -> np.ndarray:
    """Mild luminance noise, 2×2 correlated as after demosaicing, drawn from a small bank.

    It is added in place in uint8: colours are kept away from 0 and 255 by the noise's
    bound, so uint8 addition never wraps. Per-pixel independent noise would double the
    time gzip takes on these frames for no gain to the checks downstream.
    """
    bank = np.clip(np.rint(rng.normal(0.0, 1.5, (16, SIZE // 2, SIZE // 2, 1))), -_NOISE, _NOISE)
    bank = bank.astype(np.int16).astype(np.uint8)
    bank = np.repeat(np.repeat(np.repeat(bank, 2, axis=1), 2, axis=2), 3, axis=3)
    for frame, k in zip(images, rng.integers(0, len(bank), len(images)).tolist()):
        frame += bank[k]
    return images
