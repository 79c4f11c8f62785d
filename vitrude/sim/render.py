"""The vineyard renderer: perspective frames of a terraced row, with per-trunk visibility truth.

Per frame:

1. Terrain by ray casting. Near the camera the contour coordinate along a pixel's horizontal
   ray is linear in the horizontal distance ``r`` (the rows' radius of curvature is hundreds
   of metres), and the ground profile across the contour is piecewise linear (flat floors,
   sloping banks). Each ray walks the pieces it crosses and stops at the first intersection:
   closed form per piece, vectorised over pixels, most pixels done at the first piece.
2. Sky: gradient by elevation, sun glow, clouds on a cloud layer drifting with the wind.
3. Trunks, masts and canopy as textured quads (billboards for the cylinders, wall segments
   for the foliage), drawn far to near with a depth test against the terrain, each writing
   its id into an id buffer so that occlusion is measured, not guessed.
4. Sensor: illumination changes (cloud shadow on the sun), vignetting, motion blur from the yaw
   rate during the exposure, noise. JPEG happens when the bag is written.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from vitrude.camera import pixel_rays_optical
from vitrude.cvarrays import f32
from vitrude.errors import ConfigError
from vitrude.sim.scene import CameraConfig, RenderConfig
from vitrude.sim.textures import TextureSet, build_textures
from vitrude.sim.world import KIND_MAST, KIND_STAKE, KIND_TRUNK, World

_NEAR_M = 0.12
ID_BACKGROUND = -1
ID_CANOPY = -2
ID_CORDON = -3  # the cordon arms along the wire at the top of each vine

# material labels per pixel (the segmentation truth the patch datasets are cut with)
MATERIALS: tuple[str, ...] = ("sky", "floor", "bank", "distant", "canopy", "trunk", "mast", "cordon", "stake")
M_SKY, M_FLOOR, M_BANK, M_DISTANT, M_CANOPY, M_TRUNK, M_MAST, M_CORDON, M_STAKE = range(9)
_PLANT_TEX_COLS = 24
_CANOPY_BLOCK = 4  # canopy segments merged into one quad far from the camera
_CANOPY_LOD_M = 7.0  # blocks closer than this are drawn segment by segment
_ARM_LENGTH_M = 0.35  # cordon arm length each side of a trunk


@dataclass(frozen=True)
class VisibleTrunks:
    """Truth for one frame: the trunks and masts in view (arrays of length K; stakes are drawn
    and hide what is behind them, but are not listed)."""

    trunk_id: NDArray[np.int64]
    u_px: NDArray[np.float64]
    v_base_px: NDArray[np.float64]
    v_top_px: NDArray[np.float64]
    width_px: NDArray[np.float64]
    occluded_fraction: NDArray[np.float64]
    u_base_px: NDArray[np.float64]  # the axis at the base and at the top (trunks lean)
    u_top_px: NDArray[np.float64]


@dataclass(frozen=True)
class RenderedFrame:
    """A rendered image, its visibility truth, and the (H, W) int32 id buffer: the plant id at
    each pixel, -1 for terrain or sky, -2 for canopy (a free segmentation mask)."""

    image: NDArray[np.uint8]  # (H, W, 3) RGB
    visible: VisibleTrunks
    ids: NDArray[np.int32]
    labels: NDArray[np.uint8]  # (H, W) material per pixel, MATERIALS


def sun_direction(time_of_day_h: float) -> NDArray[np.float64]:
    """Unit vector towards the sun (x east, y north, z up) for a September day at 41 deg N."""
    hour_angle = math.radians(15.0 * (time_of_day_h - 13.5))  # solar noon ~13:30 local (CEST)
    decl, lat = math.radians(0.5), math.radians(41.2)
    el = math.asin(math.sin(lat) * math.sin(decl) + math.cos(lat) * math.cos(decl) * math.cos(hour_angle))
    az = math.atan2(-math.sin(hour_angle), math.tan(decl) * math.cos(lat) - math.sin(lat) * math.cos(hour_angle))
    # az measured from south towards west -> convert to an ENU direction
    east, north = -math.sin(az + math.pi), -math.cos(az + math.pi)
    el = max(el, math.radians(3.0))
    return np.array([east * math.cos(el), north * math.cos(el), math.sin(el)])


class Renderer:
    """Renders frames of ``world`` for the camera in ``camera`` with the look of ``render``."""

    def __init__(self, world: World, camera: CameraConfig, render: RenderConfig, rng: np.random.Generator) -> None:
        if any(camera.intrinsics.distortion):
            raise ConfigError(
                "camera.intrinsics.distortion: the simulator renders ideal pinhole images; set it to zeros"
            )
        self.world = world
        self.camera = camera
        self.look = render
        k = camera.intrinsics
        self.height, self.width = k.height_px, k.width_px
        self.rotation_base_optical = camera.mount.rotation_base_optical.astype(np.float64)
        rays_base = pixel_rays_optical(k).reshape(-1, 3) @ self.rotation_base_optical.T.astype(np.float32)
        self.ray_hl = np.hypot(rays_base[:, 0], rays_base[:, 1]).astype(np.float32) + np.float32(1e-9)
        self.ray_bx = rays_base[:, 0] / self.ray_hl
        self.ray_by = rays_base[:, 1] / self.ray_hl
        self.ray_dz = rays_base[:, 2].copy()
        self.ray_m = self.ray_dz / self.ray_hl
        self.ray_sec = np.sqrt(1 + self.ray_m**2)
        grid = rays_base.reshape(k.height_px, k.width_px, 3)[2::4, 2::4]
        grid_hl = np.hypot(grid[..., 0], grid[..., 1]) + np.float32(1e-9)
        self._sky_grid: dict[str, Any] = {
            "bx": grid[..., 0] / grid_hl,
            "by": grid[..., 1] / grid_hl,
            "hl": grid_hl,
            "dz": grid[..., 2],
            "shape": grid.shape[:2],
        }
        self.tex: TextureSet = build_textures(camera.profile, render.cloud_cover, rng)
        self.sun = sun_direction(render.time_of_day_h)
        self.sun_strength = 0.35 + 0.65 * min(1.0, self.sun[2] / 0.5)
        self.ambient = 0.42
        warm = np.clip(1.0 - self.sun[2] * 2.5, 0, 1)  # low sun is warmer
        self.light_tint = np.array([1.0 + 0.12 * warm, 1.0, 1.0 - 0.18 * warm], np.float32)
        self.wind_mps = rng.uniform(1.0, 4.0) * np.array([math.cos(a := rng.uniform(0, 2 * math.pi)), math.sin(a)])
        self.noise_bank = rng.normal(0.0, 1.0, (4, self.height, self.width, 3)).astype(np.float32)
        yy, xx = np.mgrid[0 : self.height, 0 : self.width].astype(np.float32)
        rr = ((xx - k.cx_px) ** 2 + (yy - k.cy_px) ** 2) / (k.cx_px**2 + k.cy_px**2)
        self.vignette = (1.0 - render.vignetting * rr)[..., None].astype(np.float32)
        self.exposure = 1.15 if camera.profile == "rgb" else 1.0
        self.floor_chunks = [_split_channels(t) for t in self.tex.floor_levels]
        self.bank_chunks = [_split_channels(t) for t in self.tex.bank_levels]
        self._prepare_objects()
        self._prepare_shadows()
        cfg = world.config
        bank_normal = np.array([0.0, -cfg.bank_height_m, cfg.bank_width_m])
        self.bank_sun = max(0.0, float(bank_normal @ self.sun) / float(np.linalg.norm(bank_normal)))

    def _prepare_objects(self) -> None:
        """Per-plant textures (RGBA, one per kind and style) and canopy segment arrays."""
        pl = self.world.plants
        self.plant_rgba: dict[tuple[int, int], NDArray[np.float32]] = {}
        for kind, textures in ((KIND_TRUNK, self.tex.bark), (KIND_MAST, self.tex.masts), (KIND_STAKE, self.tex.stakes)):
            for style, tex in enumerate(textures):
                self.plant_rgba[(kind, style)] = _with_alpha(tex)
        for key in list(self.plant_rgba):
            assert self.plant_rgba[key].shape[1] == _PLANT_TEX_COLS
        self._scratch = {t.shape: t.copy() for t in self.plant_rgba.values()}
        self.plant_tint = (pl.tint * self.light_tint).astype(np.float32)
        self._prepare_canopy()
        self._row_tangent = self.world.contour.unit_tangent(pl.xyz_m[:, 0])
        self._plant_material = np.array([M_TRUNK, M_MAST, M_STAKE], np.uint8)[pl.kind]  # per plant id
        bark = np.mean([t.mean(axis=(0, 1)) for t in self.tex.bark], axis=0)
        self._arm_colour = tuple(
            float(v) for v in bark * 0.75 * (self.ambient + 0.25 * self.sun_strength) * self.light_tint
        )

    def _prepare_canopy(self) -> None:
        """Canopy segments, and blocks of up to _CANOPY_BLOCK consecutive segments of a row that
        stand in for them far from the camera (level of detail: fewer, longer quads)."""
        segs = self.world.canopy
        a = np.array([s.start_xy_m for s in segs]).reshape(-1, 2)
        b = np.array([s.end_xy_m for s in segs]).reshape(-1, 2)
        z = np.array([s.z_m for s in segs])
        variant = np.array([s.variant for s in segs], np.int64)
        rows = np.array([s.row for s in segs], np.int64)
        blocks: list[list[int]] = []
        for row in np.unique(rows):
            members = np.nonzero(rows == row)[0].tolist()
            blocks.extend(members[i : i + _CANOPY_BLOCK] for i in range(0, len(members), _CANOPY_BLOCK))
        self._canopy_single = {"a": a, "b": b, "z": z, "variant": variant, "n": np.ones(len(segs), np.int64)}
        self._canopy_blocks = {
            "a": np.array([a[m[0]] for m in blocks]).reshape(-1, 2),
            "b": np.array([b[m[-1]] for m in blocks]).reshape(-1, 2),
            "z": np.array([z[m[0]] for m in blocks]),
            "variant": np.array([variant[m[0]] for m in blocks], np.int64),
            "n": np.array([len(m) for m in blocks], np.int64),
        }
        self._canopy_members = [np.array(m, np.int64) for m in blocks]
        self._canopy_tex = {
            (v, n): np.ascontiguousarray(np.tile(tex, (1, n, 1)))
            for v, tex in enumerate(self.tex.canopy)
            for n in range(1, _CANOPY_BLOCK + 1)
        }

    def _canopy_elements(self, cam) -> dict[str, NDArray[Any]]:
        """The canopy quads to draw from here: single segments near the camera, blocks far away."""
        blocks = self._canopy_blocks
        da = np.hypot(blocks["a"][:, 0] - cam[0], blocks["a"][:, 1] - cam[1])
        db = np.hypot(blocks["b"][:, 0] - cam[0], blocks["b"][:, 1] - cam[1])
        mid = 0.5 * (blocks["a"] + blocks["b"])
        dm = np.hypot(mid[:, 0] - cam[0], mid[:, 1] - cam[1])
        near_dist = np.minimum(np.minimum(da, db), dm)
        in_range = near_dist < self.look.max_range_m + 1.0
        near = np.nonzero(in_range & (near_dist < _CANOPY_LOD_M))[0]
        far = np.nonzero(in_range & (near_dist >= _CANOPY_LOD_M))[0]
        singles = np.concatenate([self._canopy_members[i] for i in near]) if len(near) else np.zeros(0, np.int64)
        single = self._canopy_single
        return {key: np.concatenate([single[key][singles], blocks[key][far]]) for key in single}

    def _prepare_shadows(self) -> None:
        """Where the canopy's shadow falls on the floor, across the contour (alley-local metres)."""
        cfg = self.world.config
        s = self.sun
        horiz = max(math.hypot(s[0], s[1]), 1e-3)
        tan_el = s[2] / horiz
        shift_per_m = -s[1] / horiz / tan_el  # lateral shift of the shadow per metre of height
        h_mid = 0.5 * (cfg.canopy_bottom_m + cfg.canopy_top_m)
        self.shadow_centres = [side * cfg.row_spacing_m + shift_per_m * h_mid for side in (-0.5, 0.5)]
        self.shadow_half_width = 0.5 * cfg.canopy_thickness_m + 0.5 * abs(shift_per_m) * (
            cfg.canopy_top_m - cfg.canopy_bottom_m
        )

    # ------------------------------------------------------------------------------------------
    def render(
        self, pose_xyyaw: NDArray[np.float64], t_s: float, yaw_rate_rps: float, rng: np.random.Generator
    ) -> RenderedFrame:
        """One frame with the robot's base at ``pose_xyyaw`` (map frame) at scene time ``t_s``."""
        cam_pos, r_world_opt = self._camera_pose(pose_xyyaw)
        c, s = np.float32(math.cos(pose_xyyaw[2])), np.float32(math.sin(pose_xyyaw[2]))
        ux = c * self.ray_bx - s * self.ray_by  # horizontal unit direction of each ray, world
        uy = s * self.ray_bx + c * self.ray_by
        hit_r, piece, geometry = self._cast_terrain(cam_pos, f32(ux), f32(uy))
        geometry["yaw_cos"], geometry["yaw_sin"] = c, s
        sun_gain = self._sun_visibility(t_s)
        colour, kind = self._shade_background(cam_pos, hit_r, piece, geometry, sun_gain, t_s)
        image = colour.reshape(self.height, self.width, 3)
        bg_depth = hit_r.reshape(self.height, self.width)
        ids = np.full((self.height, self.width), ID_BACKGROUND, np.int32)
        visible = self._draw_objects(image, ids, bg_depth, cam_pos, r_world_opt, sun_gain)
        labels = self._labels(kind, ids)
        return RenderedFrame(self._sensor(image, yaw_rate_rps, rng), visible, ids, labels)

    def _labels(self, kind: NDArray[np.int8], ids: NDArray[np.int32]) -> NDArray[np.uint8]:
        """(H, W) material of each pixel from the terrain kinds and the object id buffer."""
        terrain = np.array([M_FLOOR, M_BANK, M_DISTANT, M_SKY], np.uint8)[kind]
        terrain[(kind == 3) & (self.ray_dz < 0)] = M_DISTANT  # haze below the horizon
        labels = terrain.reshape(self.height, self.width)
        labels[ids == ID_CANOPY] = M_CANOPY
        labels[ids == ID_CORDON] = M_CORDON
        plant = ids >= 0
        labels[plant] = self._plant_material[ids[plant]]
        return labels

    # ---- camera ------------------------------------------------------------------------------
    def _camera_pose(self, pose: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        x, y, yaw = (float(v) for v in pose[:3])
        c, s = math.cos(yaw), math.sin(yaw)
        rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        ground = float(self.world.surface_height_m(x, y))
        cam = np.array([x, y, ground]) + rz @ self.camera.mount.translation_base_m
        return cam, rz @ self.rotation_base_optical

    # ---- terrain -----------------------------------------------------------------------------
    def _terrain_pieces(self, c_cam: float) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """(P, 5) pieces [c_start, c_end, z_ref, c_ref, slope dz/dc] around the camera, sorted
        by c, and (P,) whether each piece lies outside the planted terraces (drawn as far hill)."""
        cfg = self.world.config
        p, b, h = cfg.terrace_pitch_m, cfg.bank_width_m, cfg.bank_height_m
        j0 = int(math.floor((c_cam + p / 2) / p))
        lo_c = (j0 - 3) * p + p / 2 - b / 2
        pieces = [[-1e6, lo_c, (j0 - 3) * h, lo_c, 0.25 * h / p]]  # the valley falling away
        outside = [True]
        for k in range(j0 - 3, j0 + 3):
            lo, hi = k * p - p / 2 + b / 2, k * p + p / 2 - b / 2
            if k > j0 - 3:
                pieces.append([lo, hi, k * h, lo, 0.0])
                outside.append(not 0 <= k < cfg.n_terraces)
            pieces.append([hi, hi + b, k * h, hi, h / b])
            outside.append(not 0 <= k < cfg.n_terraces)  # the top terrace has its bank too
        top_c = (j0 + 2) * p + p / 2 + b / 2
        pieces.append([top_c, 1e6, (j0 + 3) * h, top_c, 0.8 * h / p])  # the hill above
        outside.append(True)
        return np.array(pieces), np.array(outside)

    def _cast_terrain(
        self, cam: NDArray[np.float64], ux: NDArray[np.float32], uy: NDArray[np.float32]
    ) -> tuple[NDArray[np.float32], NDArray[np.int32], dict[str, Any]]:
        """Horizontal distance to the first terrain hit per ray (inf: none) and the piece hit."""
        contour = self.world.contour
        m = self.ray_m  # dz per metre of horizontal travel (the robot stays level)
        c_cam = float(contour.c_of(np.array(cam[0]), np.array(cam[1])))
        g = uy - np.float32(contour.slope(cam[0])) * ux  # dc per metre of horizontal travel
        pieces, outside = self._terrain_pieces(c_cam)
        n_pieces = len(pieces)
        i0 = int(np.clip(np.searchsorted(pieces[:, 1], c_cam), 0, n_pieces - 1))
        far = np.float32(160.0)
        zc = np.float32(cam[2])
        c0 = np.float32(c_cam)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            # step 0: every ray starts in the camera's own piece (scalar parameters)
            ca, cb, zr, cr, sl = (np.float32(v) for v in pieces[i0])
            r = (zr + sl * (c0 - cr) - zc) / (m - sl * g)
            c_hit = c0 + g * r
            valid = (r > 0) & (c_hit >= ca - 1e-4) & (c_hit <= cb + 1e-4) & (r < far)
            hit_r = np.where(valid, r, np.float32(np.inf)).astype(np.float32)
            hit_piece = np.where(valid, i0, -1).astype(np.int32)
            rest = np.nonzero(~valid & (g != 0))[0]
            for direction in (1, -1):
                todo = rest[(g[rest] > 0) if direction > 0 else (g[rest] < 0)]
                bound = cb if direction > 0 else ca
                todo = todo[(bound - c0) / g[todo] < far]
                for idx in range(i0 + direction, n_pieces if direction > 0 else -1, direction):
                    if len(todo) == 0:
                        break
                    ca_, cb_, zr_, cr_, sl_ = (np.float32(v) for v in pieces[idx])
                    gg, mm = g[todo], m[todo]
                    r = (zr_ + sl_ * (c0 - cr_) - zc) / (mm - sl_ * gg)
                    c_hit = c0 + gg * r
                    valid = (r > 0) & (c_hit >= ca_ - 1e-4) & (c_hit <= cb_ + 1e-4) & (r < far)
                    hit_r[todo[valid]] = r[valid]
                    hit_piece[todo[valid]] = idx
                    exit_r = ((cb_ if direction > 0 else ca_) - c0) / gg
                    todo = todo[~valid & (exit_r < far)]
        ramp = self._cast_headland(cam, ux, m, g, c0, hit_r, hit_piece, far)
        geometry = {
            "ux": ux,
            "uy": uy,
            "m": m,
            "g": g,
            "c_cam": c0,
            "slope": pieces[:, 4].astype(np.float32),
            "outside": outside,
            "z_ref": pieces[:, 2],
            "ramp_piece": ramp,
        }
        return hit_r, hit_piece, geometry

    def _cast_headland(self, cam, ux, m, g, c0, hit_r, hit_piece, far) -> int:
        """Headlands: beyond the row ends the terraces give way to ramps (one plane through the
        alley centres). A ray's terrace hit counts only inside the rows' x range; outside it the
        ramp's does. Edits ``hit_r``/``hit_piece`` in place; returns the ramp's piece index."""
        lo, hi = self.world.rows_x_range_m
        slope = np.float32(self.world.ramp_slope())
        zc = np.float32(cam[2])
        cam_inside = lo <= cam[0] <= hi
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            # where each ray crosses the rows' x boundaries (horizontal distance)
            r_lo = (np.float32(lo) - np.float32(cam[0])) / ux
            r_hi = (np.float32(hi) - np.float32(cam[0])) / ux
            r_in = np.where(r_lo < r_hi, r_lo, r_hi)  # entering the x range
            r_out = np.where(r_lo < r_hi, r_hi, r_lo)  # leaving it
            r_ramp = (slope * c0 - zc) / (m - slope * g)
            ramp_ok = (r_ramp > 0) & (r_ramp < far)
            if cam_inside:
                terrace_ok = np.isfinite(hit_r) & (hit_r <= r_out)
                ramp_ok &= r_ramp > r_out
            else:
                terrace_ok = np.isfinite(hit_r) & (hit_r >= r_in) & (hit_r <= r_out) & (r_in > 0)
                ramp_ok &= ~((r_ramp >= r_in) & (r_ramp <= r_out) & (r_in > 0))
                ramp_ok &= ~(terrace_ok & (hit_r < r_ramp))
        ramp_index = -2  # a virtual piece: floor material, slope of the ramp
        use_ramp = ramp_ok & ~(terrace_ok & (hit_r < r_ramp))
        # neither counts (a ray from the headland into the rows, whose terrace hit we did not
        # trace from the row ends): the ramp stands in for the terraces' average slope
        use_ramp |= ~use_ramp & ~terrace_ok & (r_ramp > 0) & (r_ramp < far)
        hit_r[:] = np.where(use_ramp, r_ramp, np.where(terrace_ok, hit_r, np.float32(np.inf)))
        hit_piece[:] = np.where(use_ramp, ramp_index, np.where(terrace_ok, hit_piece, -1))
        return ramp_index

    # ---- background shading ------------------------------------------------------------------
    def _sun_visibility(self, t_s: float) -> float:
        """1 in full sun, lower while a cloud drifts over the sun (the illumination changes)."""
        s = self.sun
        u = s[0] / (s[2] + 0.05) * 120.0 + self.wind_mps[0] * t_s * 0.4
        v = s[1] / (s[2] + 0.05) * 120.0 + self.wind_mps[1] * t_s * 0.4
        clouds = self.tex.clouds
        cover = float(clouds[int(v) % clouds.shape[0], int(u) % clouds.shape[1]])
        return 1.0 - self.look.cloud_shadow_strength * min(1.0, 1.5 * cover)

    def _shade_background(self, cam, hit_r, piece, geo, sun_gain, t_s) -> tuple[NDArray[np.float32], NDArray[np.int8]]:
        """(N, 3) colour of every pixel's terrain hit or sky, and its (N,) terrain kind
        (0 floor, 1 bank, 2 beyond the terraces, 3 nothing hit), full-frame array operations."""
        kind = self._piece_kind(geo)[piece + 2]  # 0 floor, 1 bank, 2 beyond the terraces, 3 nothing hit
        sky = kind == 3
        r = np.where(sky, np.float32(0), hit_r)
        x = np.float32(cam[0]) + r * geo["ux"]
        y = np.float32(cam[1]) + r * geo["uy"]
        c_hit = geo["c_cam"] + geo["g"] * r
        dist3 = r * self.ray_sec
        footprint = dist3 / np.float32(self.camera.intrinsics.fx_px)
        sun = self.sun_strength * sun_gain
        colour, shade_noise = self._floor_colour(x, y, c_hit, footprint, kind == 0)
        shadow = np.where(piece >= 0, self._canopy_shadow(c_hit, shade_noise), np.float32(1.0))
        light = self.ambient + np.float32(sun * float(self.sun[2])) * shadow
        i_bank, i_out = np.nonzero(kind == 1)[0], np.nonzero(kind == 2)[0]
        if len(i_bank):
            z = np.float32(cam[2]) + r[i_bank] * self.ray_m[i_bank]
            zb = z - geo["z_ref"][piece[i_bank]].astype(np.float32)
            colour[i_bank] = self._bank_colour(x[i_bank], zb, footprint[i_bank])
            light[i_bank] = self.ambient + sun * self.bank_sun
        if len(i_out):
            colour[i_out] = self._hill_colour(c_hit[i_out], dist3[i_out])
            light[i_out] = self.ambient + sun * 0.6
        _scale_rows(colour, light)
        colour *= self.light_tint
        fog = 1.0 - np.exp(dist3 * np.float32(-1.0 / self.look.haze_distance_m))
        _lerp_rows(colour, self.tex.haze, fog)
        i_sky = np.nonzero(sky)[0]
        colour[i_sky] = self._sky_image(geo, t_s)[i_sky]
        # below the horizon with nothing hit within range: the far side of the valley in haze
        low = i_sky[self.ray_dz[i_sky] < 0]
        depth_cue = np.clip(-self.ray_m[low] * 8.0, 0, 1)[:, None]
        colour[low] = self.tex.haze * (1 - 0.35 * depth_cue) + self.tex.leaf_mean * (0.45 * depth_cue)
        return colour, kind

    def _piece_kind(self, geo) -> NDArray[np.int8]:
        """Look-up from piece index + 2 to the material kind: index 0 is the headland ramp
        (piece -2, floor), index 1 no hit (piece -1), then the terrace pieces."""
        kinds = np.where(geo["outside"], 2, np.where(geo["slope"] > 0, 1, 0)).astype(np.int8)
        return np.concatenate([[0, 3], kinds]).astype(np.int8)

    def _sky_image(self, geo, t_s: float) -> NDArray[np.float32]:
        """(N, 3) sky colour for every pixel, computed on a 4x coarser grid and upsampled."""
        yaw_c, yaw_s = geo["yaw_cos"], geo["yaw_sin"]
        bx, by = self._sky_grid["bx"], self._sky_grid["by"]
        hl = self._sky_grid["hl"]
        dirs = np.stack([(yaw_c * bx - yaw_s * by) * hl, (yaw_s * bx + yaw_c * by) * hl, self._sky_grid["dz"]], axis=-1)
        small = self._sky_colour(dirs.reshape(-1, 3), t_s).reshape(*self._sky_grid["shape"], 3)
        return f32(cv2.resize(small, (self.width, self.height), interpolation=cv2.INTER_LINEAR)).reshape(-1, 3)

    def _sky_colour(self, dirs: NDArray[np.float32], t_s: float) -> NDArray[np.float32]:
        el = np.clip(dirs[:, 2], 0.0, 1.0)
        w = np.sqrt(el)[:, None]
        col = self.tex.sky_horizon + (self.tex.sky_zenith - self.tex.sky_horizon) * w
        cos_sun = np.clip(dirs @ self.sun.astype(np.float32), -1, 1)
        glow = (0.35 * np.exp((cos_sun - 1) * 12.0) + 2.5 * (cos_sun > 0.9995))[:, None]
        col += glow * self.tex.sky_horizon
        zpos = np.maximum(dirs[:, 2], 0.02) + np.float32(0.04)
        h_c, w_c = self.tex.clouds.shape
        u = (dirs[:, 0] / zpos * 120.0 + np.float32(self.wind_mps[0] * t_s * 0.4)).astype(np.int32) % w_c
        v = (dirs[:, 1] / zpos * 120.0 + np.float32(self.wind_mps[1] * t_s * 0.4)).astype(np.int32) % h_c
        cloud = (self.tex.clouds[v, u] * np.clip(dirs[:, 2] * 8.0, 0, 1))[:, None]
        shade = 0.82 + 0.18 * np.clip(cos_sun, 0, 1)[:, None]
        return (col + (self.tex.cloud_colour * shade - col) * cloud).astype(np.float32)

    def _floor_colour(self, x, y, c_hit, footprint, is_floor) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """(N, 3) floor colour for every pixel (meaningful where ``is_floor``) and the (N,) mix
        noise; the texture level is chosen per image row (a level floor's depth is ~ the row)."""
        soil_mix, grass_rgb = self._sample_floor_rows(x, y, footprint, is_floor)
        cfg = self.world.config
        p = np.float32(cfg.terrace_pitch_m)
        local = np.abs(c_hit - np.round(c_hit / p) * p)  # metres from the alley centre
        under_row = np.exp(((local - np.float32(cfg.row_spacing_m / 2)) * np.float32(1 / 0.3)) ** 2 * np.float32(-0.5))
        tracks = np.exp(((local - np.float32(0.55)) * np.float32(1 / 0.12)) ** 2 * np.float32(-0.5))
        mix = np.ascontiguousarray(soil_mix[:, 3])
        grass = np.clip(0.85 - 0.95 * under_row - 0.5 * tracks + mix, 0, 1)
        soil = np.ascontiguousarray(soil_mix[:, :3])
        _lerp_rows(soil, grass_rgb, grass)
        return soil, mix

    def _sample_floor_rows(self, x, y, footprint, is_floor) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """Floor texture at every pixel: (N, 4) soil RGB + mix noise and (N, 3) grass RGB."""
        h, w = self.height, self.width
        levels = self.floor_chunks
        texel = self.tex.floor_texel_m
        ratio = footprint * np.float32(1.5 / texel)
        lvl = np.clip(np.floor(np.log2(np.maximum(ratio, 1e-6))) + 1, 0, len(levels) - 1).astype(np.int32)
        row_level = np.where(is_floor, lvl, -1).reshape(h, w).max(axis=1)
        soil = np.zeros((h, w, 4), np.float32)
        grass = np.zeros((h, w, 3), np.float32)
        x2, y2 = x.reshape(h, w), y.reshape(h, w)
        row = 0
        while row < h:
            level = row_level[row]
            end = row + 1
            while end < h and row_level[end] == level:
                end += 1
            if level >= 0:
                chunk_soil, chunk_grass = levels[level]
                size = chunk_soil.shape[0]
                scale = np.float32(1.0 / (texel * 2**level))
                mu = np.mod(x2[row:end] * scale - 0.5, size).astype(np.float32)
                mv = np.mod(y2[row:end] * scale - 0.5, size).astype(np.float32)
                cv2.remap(chunk_soil, mu, mv, cv2.INTER_LINEAR, dst=soil[row:end], borderMode=cv2.BORDER_WRAP)
                cv2.remap(chunk_grass, mu, mv, cv2.INTER_LINEAR, dst=grass[row:end], borderMode=cv2.BORDER_WRAP)
            row = end
        return soil.reshape(-1, 4), grass.reshape(-1, 3)

    def _canopy_shadow(self, c_hit: NDArray[np.float32], noise: NDArray[np.float32]) -> NDArray[np.float32]:
        """Fraction of direct sun reaching the floor: the canopy's dappled shadow beside each row."""
        cfg = self.world.config
        p = np.float32(cfg.terrace_pitch_m)
        local = c_hit - np.round(c_hit / p) * p
        lit = np.ones_like(c_hit)
        dapple = np.clip(0.35 + 1.2 * noise, 0.15, 0.9)
        for centre in self.shadow_centres:
            band = np.abs(local - np.float32(centre)) < np.float32(self.shadow_half_width)
            lit = np.where(band, dapple, lit)
        return lit

    def _bank_colour(self, x, z_above_foot, footprint) -> NDArray[np.float32]:
        levels = self.bank_chunks
        texel = self.tex.bank_texel_m
        h = self.world.config.bank_height_m
        v = np.clip(z_above_foot, 0, h) * np.float32((levels[0][0].shape[0] - 1) * texel / h)
        return _sample_mipmapped(levels, texel, x, v, footprint, wrap_v=False)

    def _hill_colour(self, c_hit, dist) -> NDArray[np.float32]:
        """Terraces beyond the modelled ones: canopy and soil stripes, averaged out with distance."""
        p = self.world.config.terrace_pitch_m
        phase = np.mod(c_hit / np.float32(p), 1.0)
        canopy = (np.abs(phase - 0.45) < 0.2).astype(np.float32)
        canopy = (canopy + (0.4 - canopy) * np.clip(dist / 35.0, 0, 1))[:, None]
        return self.tex.leaf_mean * canopy + self.tex.soil_mean * np.float32(0.8) * (1 - canopy)

    # ---- objects -----------------------------------------------------------------------------
    def _draw_objects(self, image, ids, bg_depth, cam, r_world_opt, sun_gain) -> VisibleTrunks:
        r_opt_world = r_world_opt.T
        plants = self._plant_quads(cam, r_opt_world, sun_gain)
        canopy = self._canopy_quads(cam, r_opt_world)
        order = sorted(
            [(d, 0, i) for i, d in enumerate(plants["depth"])] + [(d, 1, j) for j, d in enumerate(canopy["depth"])],
            key=lambda e: -e[0],
        )
        total_px: dict[int, int] = {}
        light = (self.ambient + self.sun_strength * sun_gain * 0.55) * self.light_tint
        wire_colour = tuple(float(v) * 0.8 for v in self.tex.wire)
        for depth, kind, i in order:
            if kind == 0:
                pid = int(plants["id"][i])
                tex = self._plant_texture(pid, plants["shading"][i])
                n_px = self._composite(image, ids, bg_depth, tex, plants["quad"][i], depth, pid)
                arms = plants["arms"][i]
                if arms is not None and n_px:
                    top, left, right, thickness = arms
                    for end in (left, right):
                        cv2.line(image, top, end, self._arm_colour, thickness)
                        cv2.line(ids, top, end, ID_CORDON, thickness)
                if n_px:
                    total_px[i] = n_px
            else:
                c0, c1 = canopy["cols"][i]
                tex = self._canopy_tex[canopy["texture"][i]][:, c0:c1]
                self._composite(image, ids, bg_depth, tex, canopy["quad"][i], depth, ID_CANOPY, rgb_gain=light)
                wire = canopy["wire"][i]
                if wire is not None:
                    cv2.line(image, wire[0], wire[1], wire_colour, 1)
        return self._visibility(ids, plants, total_px)

    def _plant_quads(self, cam, r_opt_world, sun_gain) -> dict[str, Any]:
        """Image quads of every trunk and mast in range, in one vectorised pass."""
        k = self.camera.intrinsics
        pl = self.world.plants
        rel_base = pl.xyz_m - cam
        horiz = np.hypot(rel_base[:, 0], rel_base[:, 1])
        sel = np.nonzero(horiz < self.look.max_range_m)[0]
        h = pl.height_m[sel]
        top_rel = rel_base[sel] + np.stack([pl.lean_xy[sel, 0] * h, pl.lean_xy[sel, 1] * h, h], axis=1)
        base_o = rel_base[sel] @ r_opt_world.T
        top_o = top_rel @ r_opt_world.T
        keep = (base_o[:, 2] + top_o[:, 2]) / 2 > _NEAR_M
        sel, base_o, top_o = sel[keep], base_o[keep], top_o[keep]
        # clip to the near plane along the axis
        for a, b in ((base_o, top_o), (top_o, base_o)):
            bad = a[:, 2] < _NEAR_M
            if np.any(bad):
                t = ((_NEAR_M - a[bad, 2]) / (b[bad, 2] - a[bad, 2]))[:, None]
                a[bad] = a[bad] + (b[bad] - a[bad]) * t
        mid_o = 0.5 * (base_o + top_o)
        up_o = r_opt_world @ np.array([0.0, 0.0, 1.0])
        side = np.cross(np.broadcast_to(up_o, mid_o.shape), mid_o)
        side /= np.linalg.norm(side, axis=1, keepdims=True) + 1e-12
        side *= np.where(side[:, :1] < 0, -1.0, 1.0)
        d = pl.diameter_m[sel][:, None]
        d_top = d * np.where(pl.kind[sel] == KIND_TRUNK, 0.8, 1.0)[:, None]
        corners = np.stack(
            [top_o - side * d_top / 2, top_o + side * d_top / 2, base_o + side * d / 2, base_o - side * d / 2], axis=1
        )
        quad = _project(corners, k)
        in_view = (
            (quad[..., 0].max(1) >= 0)
            & (quad[..., 0].min(1) < k.width_px)
            & (quad[..., 1].max(1) >= 0)
            & (quad[..., 1].min(1) < k.height_px)
        )
        sel, quad, mid_o, base_o, top_o = sel[in_view], quad[in_view], mid_o[in_view], base_o[in_view], top_o[in_view]
        mid_px = _project(mid_o[:, None, :], k)[:, 0]
        base_px = _project(base_o[:, None, :], k)[:, 0]
        top_px = _project(top_o[:, None, :], k)[:, 0]
        # horizontal cylinder shading, per plant and texture column
        to_cam = -rel_base[sel, :2] / (horiz[sel, None] + 1e-9)
        right = np.stack([to_cam[:, 1], -to_cam[:, 0]], axis=1)
        phi = np.arcsin(np.linspace(-0.95, 0.95, _PLANT_TEX_COLS))
        sun_h = self.sun[:2]
        direct = np.clip(np.outer(to_cam @ sun_h, np.cos(phi)) + np.outer(right @ sun_h, np.sin(phi)), 0, None)
        shading = self.ambient * (0.65 + 0.35 * np.cos(phi))[None, :] + self.sun_strength * sun_gain * direct
        return {
            "id": pl.ids[sel],
            "quad": quad.astype(np.float32),
            "depth": horiz[sel],
            "u_px": mid_px[:, 0],
            "v_base_px": base_px[:, 1],
            "v_top_px": top_px[:, 1],
            "u_base_px": base_px[:, 0],
            "u_top_px": top_px[:, 0],
            "width_px": k.fx_px * pl.diameter_m[sel] / mid_o[:, 2],
            "arms": self._cordon_arms(sel, cam, r_opt_world),
            "shading": shading.astype(np.float32),
        }

    def _cordon_arms(self, sel: NDArray[np.int64], cam, r_opt_world) -> list[Any]:
        """For each trunk in ``sel``: its two cordon arms along the row as image segments
        (top, left end, right end, thickness px), or None (masts, stakes, or behind the camera)."""
        k = self.camera.intrinsics
        pl = self.world.plants
        h = pl.height_m[sel]
        top = pl.xyz_m[sel] + np.column_stack([pl.lean_xy[sel, 0] * h, pl.lean_xy[sel, 1] * h, h])
        along = np.column_stack([self._row_tangent[sel] * _ARM_LENGTH_M, np.full(len(sel), 0.04)])
        pts = np.stack([top, top - along, top + along], axis=1) - cam  # (S, 3, 3)
        opt = pts @ r_opt_world.T
        px = _project(np.where(opt[..., 2:3] > _NEAR_M, opt, 1.0), k)
        out: list[Any] = []
        for j, pid in enumerate(sel):
            if pl.kind[pid] != KIND_TRUNK or np.any(opt[j, :, 2] < _NEAR_M) or np.any(np.abs(px[j]) > 8000):
                out.append(None)
                continue
            thickness = int(max(1, round(k.fx_px * 0.025 / opt[j, 0, 2])))
            p = [(int(round(u)), int(round(v))) for u, v in px[j]]
            out.append((p[0], p[1], p[2], thickness))
        return out

    def _plant_texture(self, pid: int, shading: NDArray[np.float32]) -> NDArray[np.float32]:
        pl = self.world.plants
        base = self.plant_rgba[(int(pl.kind[pid]), int(pl.style[pid]))]
        tex = self._scratch[base.shape]
        np.multiply(base[..., :3], (shading[:, None] * self.plant_tint[pid])[None], out=tex[..., :3])
        return tex

    def _canopy_quads(self, cam, r_opt_world) -> dict[str, Any]:
        """Image quads of the canopy wall segments in range, facing the camera."""
        k = self.camera.intrinsics
        cfg = self.world.config
        elements = self._canopy_elements(cam)
        a, b, z = elements["a"], elements["b"], elements["z"]
        sel = np.arange(len(a))
        along = b - a
        normal = np.stack([-along[:, 1], along[:, 0]], axis=1)
        normal /= np.linalg.norm(normal, axis=1, keepdims=True) + 1e-12
        normal *= np.where(np.sum(normal * (cam[:2] - a), axis=1) < 0, -1.0, 1.0)[:, None]
        off = normal * cfg.canopy_thickness_m / 2
        a2, b2 = a + off, b + off
        z0 = z + cfg.canopy_bottom_m - 0.12
        z1 = z + cfg.canopy_top_m + 0.05
        cw = np.stack(
            [
                np.column_stack([a2, z1]),
                np.column_stack([b2, z1]),
                np.column_stack([b2, z0]),
                np.column_stack([a2, z0]),
            ],
            axis=1,
        )
        co = (cw - cam) @ r_opt_world.T  # (S, 4, 3)
        za, zb = co[:, 0, 2], co[:, 1, 2]
        keep = (za > _NEAR_M) | (zb > _NEAR_M)
        sel, co, cw, a, b, z = sel[keep], co[keep], cw[keep], a[keep], b[keep], z[keep]
        za, zb = co[:, 0, 2], co[:, 1, 2]
        u0 = np.zeros(len(sel))
        u1 = np.ones(len(sel))
        cut_a = za < _NEAR_M
        cut_b = zb < _NEAR_M
        t = np.where(cut_a | cut_b, (_NEAR_M + 0.01 - za) / np.where(zb != za, zb - za, 1.0), 0.0)[:, None]
        new_a0, new_a3 = co[:, 0] + (co[:, 1] - co[:, 0]) * t, co[:, 3] + (co[:, 2] - co[:, 3]) * t
        co[cut_a, 0], co[cut_a, 3] = new_a0[cut_a], new_a3[cut_a]
        co[cut_b, 1], co[cut_b, 2] = new_a0[cut_b], new_a3[cut_b]
        u0 = np.where(cut_a, t[:, 0], u0)
        u1 = np.where(cut_b, t[:, 0], u1)
        quad = _project(co, k)
        in_view = (
            (quad[..., 0].max(1) >= 0)
            & (quad[..., 0].min(1) < k.width_px)
            & (quad[..., 1].max(1) >= 0)
            & (quad[..., 1].min(1) < k.height_px)
        )
        w_single = self.tex.canopy[0].shape[1]
        cols, wires = [], []
        zw = z + cfg.canopy_bottom_m - 0.05
        pa = (np.column_stack([a, zw]) - cam) @ r_opt_world.T
        pb = (np.column_stack([b, zw]) - cam) @ r_opt_world.T
        wire_ok = (pa[:, 2] > _NEAR_M) & (pb[:, 2] > _NEAR_M)
        pa_px = _project(np.where(wire_ok[:, None], pa, 1.0)[:, None], k)[:, 0]
        pb_px = _project(np.where(wire_ok[:, None], pb, 1.0)[:, None], k)[:, 0]
        for i in range(len(sel)):
            w = w_single * int(elements["n"][sel[i]])
            c0 = int(u0[i] * (w - 1))
            cols.append((c0, max(c0 + 2, int(u1[i] * (w - 1)) + 1)))
            ok = wire_ok[i] and np.all(np.abs(np.concatenate([pa_px[i], pb_px[i]])) < 8000)
            wires.append(((int(pa_px[i, 0]), int(pa_px[i, 1])), (int(pb_px[i, 0]), int(pb_px[i, 1]))) if ok else None)
        depth = np.min(np.hypot(cw[..., 0] - cam[0], cw[..., 1] - cam[1]), axis=1)
        iv = np.nonzero(in_view)[0]
        return {
            "texture": [(int(elements["variant"][sel[i]]), int(elements["n"][sel[i]])) for i in iv],
            "quad": quad[iv].astype(np.float32),
            "depth": depth[iv],
            "cols": [cols[i] for i in iv],
            "wire": [wires[i] for i in iv],
        }

    def _composite(self, image, ids, bg_depth, rgba, quad, depth, elem_id, rgb_gain=None) -> int:
        """Warp an RGBA texture onto an image quad, depth-tested against the terrain. Returns how
        many pixels the quad covers in the image (before any occlusion)."""
        h_img, w_img = self.height, self.width
        x0, y0 = np.floor(quad.min(axis=0)).astype(int)
        x1, y1 = np.ceil(quad.max(axis=0)).astype(int) + 1
        x0c, y0c, x1c, y1c = max(x0, 0), max(y0, 0), min(x1, w_img), min(y1, h_img)
        if x1c <= x0c or y1c <= y0c:
            return 0
        th, tw = rgba.shape[:2]
        src = np.array([[0, 0], [tw, 0], [tw, th], [0, th]], np.float32) - 0.5
        dst = quad - np.array([x0c, y0c], np.float32)
        try:
            hom = cv2.getPerspectiveTransform(src, dst)
        except cv2.error:
            return 0
        warped = cv2.warpPerspective(
            rgba, hom, (x1c - x0c, y1c - y0c), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        )
        if warped.ndim != 3:
            return 0
        a = warped[..., 3]
        covered = a > 0.5
        n_total = int(np.count_nonzero(covered))
        if n_total == 0:
            return 0
        a = a * (bg_depth[y0c:y1c, x0c:x1c] > depth - 0.05)
        rgb = warped[..., :3] if rgb_gain is None else warped[..., :3] * rgb_gain
        region = image[y0c:y1c, x0c:x1c]
        region += (rgb - region) * a[..., None]
        ids[y0c:y1c, x0c:x1c][a > 0.5] = elem_id
        return n_total

    def _visibility(self, ids, plants: dict[str, Any], total_px: dict[int, int]) -> VisibleTrunks:
        counts = np.bincount(ids[ids >= 0].ravel(), minlength=len(self.world.plants))
        rows = []
        for i, n_total in total_px.items():
            u = float(plants["u_px"][i])
            pid = int(plants["id"][i])
            if not (0 <= u < self.width) or self._plant_material[pid] == M_STAKE:
                continue
            visible = min(int(counts[pid]), n_total)
            rows.append(
                (
                    pid,
                    u,
                    plants["v_base_px"][i],
                    plants["v_top_px"][i],
                    plants["width_px"][i],
                    1.0 - visible / n_total,
                    plants["u_base_px"][i],
                    plants["u_top_px"][i],
                )
            )
        rows.sort()
        arr = np.array(rows, dtype=np.float64).reshape(-1, 8)
        return VisibleTrunks(
            trunk_id=arr[:, 0].astype(np.int64),
            u_px=arr[:, 1],
            v_base_px=arr[:, 2],
            v_top_px=arr[:, 3],
            width_px=arr[:, 4],
            occluded_fraction=arr[:, 5],
            u_base_px=arr[:, 6],
            u_top_px=arr[:, 7],
        )

    # ---- sensor ------------------------------------------------------------------------------
    def _sensor(self, image: NDArray[np.float32], yaw_rate_rps: float, rng: np.random.Generator) -> NDArray[np.uint8]:
        img = image * (self.exposure * self.vignette)
        if self.look.motion_blur:
            blur_px = abs(yaw_rate_rps) * self.camera.intrinsics.fx_px * self.camera.exposure_ms / 1000.0
            if blur_px >= 1.5:
                k = int(round(blur_px))
                img = cv2.blur(img, (k, 1))
        noise = self.noise_bank[int(rng.integers(len(self.noise_bank)))]
        if rng.random() < 0.5:
            noise = noise[::-1]
        sigma = self.camera.noise_sigma_dn / 255.0
        img = img + noise * (sigma * (0.6 + 0.6 * np.sqrt(np.clip(img, 0, 1))))
        return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _project(points_o: NDArray[np.float64], k: Any) -> NDArray[np.float64]:
    """(..., 3) optical-frame points -> (..., 2) pixels."""
    z = points_o[..., 2]
    return np.stack([k.fx_px * points_o[..., 0] / z + k.cx_px, k.fy_px * points_o[..., 1] / z + k.cy_px], axis=-1)


def _split_channels(tex: NDArray[np.float32]) -> list[NDArray[np.float32]]:
    """(H, W, C) -> contiguous chunks of at most 4 channels (what cv2.remap takes)."""
    return [np.ascontiguousarray(tex[..., c0 : c0 + 4]) for c0 in range(0, tex.shape[2], 4)]


def _remap_points(
    chunks: list[NDArray[np.float32]], u: NDArray[np.float32], v: NDArray[np.float32], wrap_v: bool
) -> NDArray[np.float32]:
    """Bilinear lookup of a texture (given as channel chunks) at N texel coordinates (u, v) with
    cv2.remap; u wraps, v wraps or clamps. Returns (N, C)."""
    h, w = chunks[0].shape[:2]
    n = len(u)
    cols = 1024
    rows = -(-n // cols)
    mu = np.zeros(rows * cols, np.float32)
    mv = np.zeros(rows * cols, np.float32)
    mu[:n] = np.mod(u, w)
    mv[:n] = np.mod(v, h) if wrap_v else np.clip(v, 0, h - 1)
    map_u, map_v = mu.reshape(rows, cols), mv.reshape(rows, cols)
    border = cv2.BORDER_WRAP if wrap_v else cv2.BORDER_REFLECT
    parts = []
    for chunk in chunks:
        out = f32(cv2.remap(chunk, map_u, map_v, interpolation=cv2.INTER_LINEAR, borderMode=border))
        parts.append(out.reshape(rows * cols, -1)[:n])
    return np.concatenate(parts, axis=1) if len(parts) > 1 else parts[0]


def _sample_mipmapped(
    levels: list[list[NDArray[np.float32]]], texel_m: float, u_m, v_m, footprint_m, wrap_v: bool = True
) -> NDArray[np.float32]:
    """Sample a mip-mapped texture (levels of channel chunks) at metric coordinates, bilinear in
    the level whose texel matches the pixel footprint (finer levels alias, coarser ones blur)."""
    ratio = footprint_m * np.float32(1.5 / texel_m)
    lvl = np.clip(np.floor(np.log2(np.maximum(ratio, 1e-6))) + 1, 0, len(levels) - 1).astype(np.int32)
    n_channels = sum(c.shape[2] for c in levels[0])
    out = np.empty((len(u_m), n_channels), np.float32)
    for level, chunks in enumerate(levels):
        sel = np.nonzero(lvl == level)[0]
        if len(sel) == 0:
            continue
        scale = np.float32(1.0 / (texel_m * 2**level))
        out[sel] = _remap_points(chunks, u_m[sel] * scale - 0.5, v_m[sel] * scale - 0.5, wrap_v)
    return out


def _with_alpha(rgb: NDArray[np.float32]) -> NDArray[np.float32]:
    """(H, W, 3) -> (H, W, 4) with an opaque alpha channel."""
    return np.concatenate([rgb, np.ones(rgb.shape[:2] + (1,), np.float32)], axis=2)


def _merge3(w: NDArray[np.float32]) -> NDArray[np.float32]:
    """(N,) -> (N, 3) with the value repeated per channel (cv2.merge: far faster than numpy)."""
    w = np.ascontiguousarray(w, dtype=np.float32)
    return f32(cv2.merge([w, w, w])).reshape(-1, 3)


def _scale_rows(colour: NDArray[np.float32], w: NDArray[np.float32]) -> None:
    """colour (N, 3) *= w (N,), in place."""
    cv2.multiply(colour, _merge3(w), dst=colour)


def _lerp_rows(colour: NDArray[np.float32], target: NDArray[np.float32], w: NDArray[np.float32]) -> None:
    """colour (N, 3) += (target - colour) * w (N,), in place; target is (N, 3) or (3,)."""
    if target.ndim == 1:
        target = np.broadcast_to(target.astype(np.float32), colour.shape)
    diff = cv2.subtract(np.ascontiguousarray(target, np.float32), colour)
    cv2.multiply(diff, _merge3(w), dst=diff)
    cv2.add(colour, diff, dst=colour)
