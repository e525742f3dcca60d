"""Axes that edit the compiled MuJoCo model at reset: camera, lighting, background texture.

Pitfalls handled (docs/design.md §7.7): camera and light pose edits are stale until `mj_forward`
(the base class calls `ctx.run_forward()` after `_model`); texture pixel edits need
`mjr_uploadTexture` on the live render context (`ctx.upload_texture`). Every array is saved on
first touch and written back by `restore()`.
"""

from __future__ import annotations

import math
from typing import ClassVar

import mujoco
import numpy as np

from .base import Perturbation, PerturbationError, SimContext, axis_angle_quat, quat_conj, quat_mul, rotate_vec

CAMERA_MODES = ("azimuth", "elevation", "distance", "jitter")


def _id(model, kind, name: str) -> int:
    i = mujoco.mj_name2id(model, kind, name)
    if i < 0:
        raise PerturbationError(f"no {kind.name.split('_')[-1].lower()} named {name!r} in the model")
    return i


class Camera(Perturbation):
    """One mode per episode (LIBERO-Plus §3.2A): azimuth ±15L deg about a vertical axis through the
    pivot; elevation +3L deg about the horizontal pivot axis (LIBERO-Plus uses +15 at its top level);
    distance ×(1 + 0.2L); look-at jitter ±2L deg yaw and pitch. Only the front camera moves."""

    axis: ClassVar[str] = "camera"
    hooks = frozenset({"model"})

    def _model(self, ctx: SimContext, rng: np.random.Generator) -> None:
        m, d = ctx.model, ctx.data
        cid = _id(m, mujoco.mjtObj.mjOBJ_CAMERA, ctx.front_camera)
        modes = tuple(self.options.get("modes", CAMERA_MODES))
        mode = str(modes[int(rng.integers(len(modes)))])
        self.save(m, "cam_pos", cid)
        self.save(m, "cam_quat", cid)
        L = self.level
        # Work in world frame, then map back into the camera's parent body frame.
        body = m.cam_bodyid[cid]
        mujoco.mj_kinematics(m, d)
        bpos, bquat = d.xpos[body].copy(), d.xquat[body].copy()
        pos_w = bpos + rotate_vec(bquat, m.cam_pos[cid])
        quat_w = quat_mul(bquat, m.cam_quat[cid])
        pivot = np.asarray(ctx.workspace_center, dtype=float)
        if mode == "azimuth":
            ang = math.radians(15.0 * L) * (1 if rng.random() < 0.5 else -1)
            q = axis_angle_quat([0, 0, 1], ang)
            pos_w = pivot + rotate_vec(q, pos_w - pivot)
            quat_w = quat_mul(q, quat_w)
            self.params.update(mode=mode, azimuth_deg=math.degrees(ang))
        elif mode == "elevation":
            # Horizontal axis through the pivot, perpendicular to the pivot->camera direction.
            r = pos_w - pivot
            ax = np.cross(r, [0.0, 0.0, 1.0])
            if np.linalg.norm(ax) < 1e-9:
                ax = np.array([0.0, 1.0, 0.0])
            ang = math.radians(3.0 * L)
            q = axis_angle_quat(ax, ang)
            pos_w = pivot + rotate_vec(q, r)
            quat_w = quat_mul(q, quat_w)
            self.params.update(mode=mode, elevation_deg=math.degrees(ang))
        elif mode == "distance":
            s = 1.0 + 0.2 * L
            pos_w = pivot + s * (pos_w - pivot)
            self.params.update(mode=mode, distance_scale=s)
        elif mode == "jitter":
            yaw = math.radians(2.0 * L) * (1 if rng.random() < 0.5 else -1)
            pitch = math.radians(2.0 * L) * (1 if rng.random() < 0.5 else -1)
            # In the camera's own frame: yaw about its up (y), pitch about its right (x) axis.
            quat_w = quat_mul(quat_w, quat_mul(axis_angle_quat([0, 1, 0], yaw), axis_angle_quat([1, 0, 0], pitch)))
            self.params.update(mode=mode, yaw_deg=math.degrees(yaw), pitch_deg=math.degrees(pitch))
        else:
            raise PerturbationError(f"camera mode must be one of {CAMERA_MODES}, got {mode!r}")
        binv = quat_conj(bquat)
        m.cam_pos[cid] = rotate_vec(binv, pos_w - bpos)
        q = quat_mul(binv, quat_w)
        m.cam_quat[cid] = q / np.linalg.norm(q)
        self.params["pos"] = [round(float(v), 4) for v in pos_w]


class Lighting(Perturbation):
    """Per episode: dark or glare diffuse scale (×{0.8..0.2} or ×{1.2..2.0} by level), light
    positions moved by up to 0.4L m, an RGB tint of strength 0.1L, and castshadow toggled (L ≥ 4).
    The headlight is scaled with the same factor so a dark scene is really dark."""

    axis: ClassVar[str] = "lighting"
    hooks = frozenset({"model"})

    def _model(self, ctx: SimContext, rng: np.random.Generator) -> None:
        m = ctx.model
        L = self.level
        dark = rng.random() < 0.5
        scale = (1.0 - 0.16 * L) if dark else (1.0 + 0.2 * L)
        tint = 1.0 + 0.1 * L * rng.uniform(-1, 1, 3)
        shift = rng.uniform(-1, 1, (max(m.nlight, 1), 3)) * 0.4 * L
        for name in ("light_diffuse", "light_specular", "light_ambient", "light_pos", "light_castshadow"):
            self.save(m, name)
        for attr in ("ambient", "diffuse", "specular"):
            self.save(m.vis.headlight, attr)
        if m.nlight:
            m.light_diffuse[:] = np.clip(m.light_diffuse * scale * tint, 0, 5)
            m.light_specular[:] = np.clip(m.light_specular * scale, 0, 5)
            m.light_ambient[:] = np.clip(m.light_ambient * scale * tint, 0, 5)
            m.light_pos[:] = m.light_pos + shift[: m.nlight]
            if L >= 4:  # shadows cost ~10x per CPU frame, so only at the top levels
                m.light_castshadow[:] = 1 - m.light_castshadow
        hl = m.vis.headlight
        hl.diffuse[:] = np.clip(np.asarray(hl.diffuse) * scale * tint, 0, 5)
        hl.ambient[:] = np.clip(np.asarray(hl.ambient) * scale * tint, 0, 5)
        hl.specular[:] = np.clip(np.asarray(hl.specular) * scale, 0, 5)
        self.params.update(kind="dark" if dark else "glare", scale=round(scale, 3),
                           tint=[round(float(v), 3) for v in tint], nlight=int(m.nlight),
                           castshadow_toggled=bool(L >= 4 and m.nlight))


def procedural_texture(kind: str, h: int, w: int, c: int, rng: np.random.Generator) -> np.ndarray:
    """Texture pixels of one of: checker, noise, gradient, stripes (robosuite's texture types idea)."""
    col_a, col_b = rng.integers(0, 256, 3), rng.integers(0, 256, 3)
    yy, xx = np.mgrid[0:h, 0:w]
    if kind == "checker":
        n = int(rng.integers(4, 16))
        mask = ((yy * n // h + xx * n // w) % 2)[..., None]
        img = np.where(mask, col_a, col_b)
    elif kind == "noise":
        base = rng.random((max(2, h // 16), max(2, w // 16), 3))
        import cv2

        img = cv2.resize(base.astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
        img = col_b + np.clip(img, 0, 1) * (col_a - col_b)
    elif kind == "gradient":
        t = (xx / max(w - 1, 1))[..., None]
        img = col_b + t * (col_a - col_b)
    elif kind == "stripes":
        n = int(rng.integers(3, 12))
        mask = ((yy * n // h) % 2)[..., None]
        img = np.where(mask, col_a, col_b)
    else:
        raise PerturbationError(f"texture kind must be checker, noise, gradient or stripes, got {kind!r}")
    img = np.clip(img, 0, 255).astype(np.uint8)
    if c == 4:
        img = np.concatenate([img, np.full((h, w, 1), 255, np.uint8)], axis=-1)
    return img[..., :c]


class Background(Perturbation):
    """The table's (and from L ≥ 3 the other background geoms') look (names in `ctx.table_geoms`;
    "mat:<name>" names a material): a procedural texture blended
    with the original by 0.2L (uploaded to the render context), or an rgba tint when untextured."""

    axis: ClassVar[str] = "background"
    hooks = frozenset({"model"})
    KINDS = ("checker", "noise", "gradient", "stripes")

    def _model(self, ctx: SimContext, rng: np.random.Generator) -> None:
        m = ctx.model
        if not ctx.table_geoms:
            raise PerturbationError("background: the env adapter named no table/background geoms")
        geoms = list(ctx.table_geoms[:1] if self.level < 3 else ctx.table_geoms)
        alpha = 0.2 * self.level
        kind = self.KINDS[int(rng.integers(len(self.KINDS)))]
        done_mats: set[int] = set()
        touched = []
        for g in geoms:
            tint = rng.integers(0, 256, 3) / 255.0
            if g.startswith("mat:"):  # a material named directly (scenes with unnamed geoms)
                gid, mid = -1, _id(m, mujoco.mjtObj.mjOBJ_MATERIAL, g[4:])
            else:
                gid = _id(m, mujoco.mjtObj.mjOBJ_GEOM, g)
                mid = int(m.geom_matid[gid])
            if mid < 0:
                self.save(m, "geom_rgba", gid)
                m.geom_rgba[gid, :3] = (1 - alpha) * m.geom_rgba[gid, :3] + alpha * tint
                touched.append((g, "geom_rgba"))
                continue
            if mid in done_mats:
                continue
            done_mats.add(mid)
            tid = _material_texture(m, mid)
            if tid >= 0 and ctx.upload_texture is not None:
                adr, h, w, c = int(m.tex_adr[tid]), int(m.tex_height[tid]), int(m.tex_width[tid]), int(m.tex_nchannel[tid])
                sl = slice(adr, adr + h * w * c)
                self.save(m, "tex_data", sl)
                self._saved.append((m, "tex_data_tid", tid, np.zeros(0)))  # marks an upload for restore()
                old = m.tex_data[sl].reshape(h, w, c).astype(np.float32)
                new = procedural_texture(kind, h, w, c, rng).astype(np.float32)
                m.tex_data[sl] = np.clip((1 - alpha) * old + alpha * new, 0, 255).astype(np.uint8).reshape(-1)
                ctx.upload_texture(tid)
                touched.append((g, f"texture:{kind}"))
            else:
                self.save(m, "mat_rgba", mid)
                m.mat_rgba[mid, :3] = (1 - alpha) * m.mat_rgba[mid, :3] + alpha * tint
                touched.append((g, "mat_rgba"))
        self.params.update(kind=kind, alpha=round(alpha, 3), edits=touched)

    def restore(self, ctx: SimContext | None = None) -> None:
        # tex_data_tid entries are markers, not arrays: drop them before the generic restore.
        tids = [i for o, a, i, _ in self._saved if a == "tex_data_tid"]
        self._saved = [s for s in self._saved if s[1] != "tex_data_tid"]
        super().restore(ctx)
        if ctx is not None and ctx.upload_texture is not None:
            for tid in tids:
                ctx.upload_texture(tid)


def _material_texture(m, mid: int) -> int:
    texid = m.mat_texid[mid]
    arr = np.atleast_1d(texid)
    for t in arr:  # MuJoCo 3 has one slot per texture role; take the first used (RGB)
        if t >= 0:
            return int(t)
    return -1
