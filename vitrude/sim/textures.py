"""Procedural textures in four bands (red, green, blue, near infrared) and camera profiles.

Materials are described by reflectance in R, G, B and NIR. Vegetation is dark in red and bright
in NIR (the red edge); soil and bark rise slowly into the NIR; the sky is dim in NIR. A camera
profile is a 3x4 matrix from (R, G, B, NIR) to the three recorded channels, which models the
paper's three PiCameras:

- ``rgb``: a normal camera with an IR-cut filter: NIR is not seen.
- ``noir``: a NoIR camera without filter: every channel also sees NIR, so foliage turns pink-grey.
- ``noir-filter``: a NoIR camera with a blue (NDVI, "Infragram") filter: the red channel is
  mostly NIR, blue is visible blue; foliage turns orange-red, the sky stays blue.

Textures are periodic (built in the Fourier domain) so that they tile without seams.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from vitrude.cvarrays import f32

PROFILE_MATRICES: dict[str, NDArray[np.float32]] = {
    "rgb": np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0]], np.float32),
    "noir": np.array([[0.62, 0, 0, 0.55], [0, 0.70, 0, 0.30], [0, 0, 0.70, 0.38]], np.float32),
    "noir-filter": np.array([[0.10, 0, 0, 0.95], [0, 0.35, 0, 0.28], [0, 0, 1.05, 0.12]], np.float32),
}

# reflectance (R, G, B, NIR) of the scene's materials
SOIL = np.array([0.46, 0.36, 0.27, 0.50], np.float32)
SOIL_DARK = np.array([0.30, 0.23, 0.17, 0.36], np.float32)
STONE = np.array([0.62, 0.60, 0.56, 0.62], np.float32)
GRASS = np.array([0.17, 0.30, 0.09, 0.58], np.float32)
GRASS_DRY = np.array([0.48, 0.44, 0.26, 0.52], np.float32)
LEAF = np.array([0.12, 0.26, 0.07, 0.62], np.float32)
LEAF_LIGHT = np.array([0.26, 0.42, 0.12, 0.70], np.float32)
BARK = np.array([0.50, 0.43, 0.36, 0.52], np.float32)
BARK_DARK = np.array([0.22, 0.18, 0.15, 0.30], np.float32)
WOOD_POST = np.array([0.36, 0.31, 0.25, 0.42], np.float32)
CONCRETE = np.array([0.66, 0.65, 0.62, 0.66], np.float32)
METAL = np.array([0.45, 0.47, 0.50, 0.46], np.float32)
SKY_ZENITH = np.array([0.26, 0.45, 0.85, 0.22], np.float32)
SKY_HORIZON = np.array([0.72, 0.80, 0.92, 0.50], np.float32)
CLOUD = np.array([0.94, 0.94, 0.95, 0.90], np.float32)
HAZE = np.array([0.56, 0.63, 0.72, 0.48], np.float32)
WIRE = np.array([0.20, 0.20, 0.21, 0.22], np.float32)
STEEL_ROD = np.array([0.16, 0.16, 0.17, 0.18], np.float32)
RUST = np.array([0.34, 0.18, 0.10, 0.36], np.float32)
STAKE_WOOD = np.array([0.24, 0.19, 0.14, 0.30], np.float32)
_STAKE_TEXTURE_SEED = 0x57A4E  # stakes have their own textures, so the scene's stream is unchanged


def to_profile(rgbn: NDArray[np.float32], profile: str) -> NDArray[np.float32]:
    """(..., 4) reflectances -> (..., 3) values as the camera ``profile`` records them."""
    return np.ascontiguousarray(rgbn @ PROFILE_MATRICES[profile].T, dtype=np.float32)


def periodic_noise(
    shape: tuple[int, int],
    rng: np.random.Generator,
    beta: float = 2.0,
    stretch: tuple[float, float] = (1.0, 1.0),
    low_cut: float = 1.0,
) -> NDArray[np.float32]:
    """Tileable fractal noise, zero mean, unit std. ``beta`` is the spectral slope; ``stretch``
    (rows, cols) > 1 makes features longer along that axis."""
    h, w = shape
    fy = np.fft.fftfreq(h)[:, None] * h * stretch[0]
    fx = np.fft.rfftfreq(w)[None, :] * w * stretch[1]
    f = np.sqrt(fx**2 + fy**2)
    amp = np.where(f < low_cut, 0.0, 1.0 / np.maximum(f, 1e-6) ** (beta / 2))
    spectrum = amp * (rng.normal(size=amp.shape) + 1j * rng.normal(size=amp.shape))
    noise = np.fft.irfft2(spectrum, s=shape)
    noise = (noise - noise.mean()) / (noise.std() + 1e-12)
    return noise.astype(np.float32)


def _smoothstep(x: NDArray[np.float32], lo: float, hi: float) -> NDArray[np.float32]:
    t = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return (t * t * (3 - 2 * t)).astype(np.float32)


def _mix(a: NDArray[np.float32], b: NDArray[np.float32], w: NDArray[np.float32]) -> NDArray[np.float32]:
    """Per-pixel mix of two (..., 4) colours/textures by weight w (...,)."""
    return (a * (1 - w[..., None]) + b * w[..., None]).astype(np.float32)


def mip_levels(texture: NDArray[np.float32], n_levels: int) -> list[NDArray[np.float32]]:
    """Level 0 is ``texture``; each next level halves the size (area averaging)."""
    levels = [texture]
    for _ in range(n_levels - 1):
        t = levels[-1]
        levels.append(f32(cv2.resize(t, (t.shape[1] // 2, t.shape[0] // 2), interpolation=cv2.INTER_AREA)))
    return levels


def soil_texture(size: int, rng: np.random.Generator) -> NDArray[np.float32]:
    """(size, size, 4) bare soil with clods and stones."""
    base = periodic_noise((size, size), rng, beta=2.2)
    fine = periodic_noise((size, size), rng, beta=0.8)
    tex = _mix(SOIL_DARK[None, None], SOIL[None, None], _smoothstep(0.55 + 0.3 * base + 0.15 * fine, 0, 1))
    stones = periodic_noise((size, size), rng, beta=1.2) > 2.3
    stone_shade = 0.8 + 0.2 * periodic_noise((size, size), rng, beta=1.0)[..., None]
    tex = np.where(stones[..., None], STONE * stone_shade, tex)
    return np.clip(tex * (1 + 0.12 * fine[..., None]), 0, 1).astype(np.float32)


def grass_texture(size: int, rng: np.random.Generator) -> NDArray[np.float32]:
    """(size, size, 4) grass: blade-like streaks, dry patches."""
    blades = periodic_noise((size, size), rng, beta=1.1, stretch=(0.25, 1.0))
    patches = periodic_noise((size, size), rng, beta=3.0)
    tex = _mix(GRASS[None, None], GRASS_DRY[None, None], _smoothstep(patches, 0.3, 1.6) * 0.8)
    tex = tex * (0.78 + 0.25 * blades[..., None])
    return np.clip(tex, 0, 1).astype(np.float32)


def bank_texture(size: tuple[int, int], rng: np.random.Generator) -> NDArray[np.float32]:
    """(H, W, 4) terrace bank: earth and schist stones with grass tufts."""
    h, w = size
    earth = soil_texture(max(h, w), rng)[:h, :w]
    stones = periodic_noise((h, w), rng, beta=2.6, stretch=(1.0, 0.5))
    tex = _mix(earth, STONE[None, None] * 0.75, _smoothstep(stones, 0.4, 0.9) * 0.7)
    tufts = _smoothstep(periodic_noise((h, w), rng, beta=2.0), 0.3, 1.2)
    tex = _mix(tex, grass_texture(max(h, w), rng)[:h, :w], tufts * 0.9)
    return tex.astype(np.float32)


def bark_textures(
    n_variants: int, rng: np.random.Generator, size: tuple[int, int] = (160, 24)
) -> list[NDArray[np.float32]]:
    """Vine bark: vertical fissures and shreds, (H, W, 4) each."""
    out = []
    h, w = size
    for _ in range(n_variants):
        fissures = periodic_noise((h, w), rng, beta=1.6, stretch=(0.12, 1.0))
        knots = periodic_noise((h, w), rng, beta=3.0)
        tex = _mix(BARK_DARK[None, None], BARK[None, None], _smoothstep(fissures + 0.3 * knots, -0.8, 0.9))
        out.append(tex)
    return out


def mast_textures(rng: np.random.Generator, size: tuple[int, int] = (256, 24)) -> list[NDArray[np.float32]]:
    """Three mast materials: treated wood, concrete, galvanised metal."""
    h, w = size
    grain = periodic_noise((h, w), rng, beta=1.4, stretch=(0.08, 1.0))
    wood = WOOD_POST[None, None] * (0.85 + 0.12 * grain[..., None])
    speck = periodic_noise((h, w), rng, beta=0.5)
    concrete = CONCRETE[None, None] * (0.92 + 0.06 * speck[..., None])
    streak = periodic_noise((h, w), rng, beta=2.5, stretch=(0.2, 1.0))
    metal = METAL[None, None] * (0.9 + 0.08 * streak[..., None])
    return [np.clip(t, 0, 1).astype(np.float32) for t in (wood, concrete, metal)]


def stake_textures(rng: np.random.Generator, size: tuple[int, int] = (256, 24)) -> list[NDArray[np.float32]]:
    """Two vine-stake materials, (H, W, 4) each: a dark steel rod with rust streaks and a
    planed wooden stake. Both smooth and straight-edged, unlike bark."""
    h, w = size
    streak = periodic_noise((h, w), rng, beta=1.8, stretch=(0.15, 1.0))
    steel = _mix(STEEL_ROD[None, None], RUST[None, None], _smoothstep(streak, 0.6, 1.6) * 0.6)
    grain = periodic_noise((h, w), rng, beta=1.4, stretch=(0.08, 1.0))
    wood = STAKE_WOOD[None, None] * (0.9 + 0.08 * grain[..., None])
    return [np.clip(t, 0, 1).astype(np.float32) for t in (steel, wood)]


def canopy_textures(
    n_variants: int, rng: np.random.Generator, size: tuple[int, int] = (96, 128)
) -> list[NDArray[np.float32]]:
    """Foliage with holes and ragged edges: (H, W, 5) = RGBN + alpha. Row 0 is the top."""
    h, w = size
    out = []
    rows = np.linspace(0, 1, h, dtype=np.float32)[:, None]
    for _ in range(n_variants):
        leaves = periodic_noise((h, w), rng, beta=1.3)
        light = _smoothstep(periodic_noise((h, w), rng, beta=1.8), -0.5, 1.5)
        colour = _mix(LEAF[None, None], LEAF_LIGHT[None, None], light) * (
            0.75 + 0.3 * _smoothstep(leaves, -1, 2)[..., None]
        )
        # density: thin at the top and bottom, ragged
        envelope = 1.0 - np.abs(rows - 0.45) * 2.1 + 0.25 * periodic_noise((h, w), rng, beta=2.2, stretch=(1.0, 0.5))
        alpha = _smoothstep(envelope + 0.35 * leaves, 0.0, 0.35)
        out.append(np.concatenate([np.clip(colour, 0, 1), alpha[..., None]], axis=2).astype(np.float32))
    return out


def cloud_texture(size: tuple[int, int], cover: float, rng: np.random.Generator) -> NDArray[np.float32]:
    """(H, W) cloud opacity in [0, 1]; ``cover`` is the fraction of sky covered."""
    noise = periodic_noise(size, rng, beta=2.6, stretch=(1.0, 0.6))
    threshold = np.quantile(noise, 1.0 - cover) if cover > 0 else np.inf
    return _smoothstep(noise, float(threshold) - 0.25, float(threshold) + 0.9)


@dataclass(frozen=True)
class TextureSet:
    """All textures of a scene as one camera profile records them (3-channel float32)."""

    floor_levels: list[NDArray[np.float32]]  # (S, S, 7): soil RGB, mix noise, grass RGB
    floor_texel_m: float
    bank_levels: list[NDArray[np.float32]]
    bank_texel_m: float
    bark: list[NDArray[np.float32]]
    masts: list[NDArray[np.float32]]
    stakes: list[NDArray[np.float32]]
    canopy: list[NDArray[np.float32]]  # RGB + alpha
    clouds: NDArray[np.float32]
    sky_zenith: NDArray[np.float32]
    sky_horizon: NDArray[np.float32]
    cloud_colour: NDArray[np.float32]
    haze: NDArray[np.float32]
    wire: NDArray[np.float32]
    leaf_mean: NDArray[np.float32]
    soil_mean: NDArray[np.float32]


def build_textures(profile: str, cloud_cover: float, rng: np.random.Generator) -> TextureSet:
    """Every texture of a scene in ``profile``'s colours. Deterministic for the rng state."""
    floor_size = 1024
    soil = to_profile(soil_texture(floor_size, rng), profile)
    grass = to_profile(grass_texture(floor_size, rng), profile)
    mixn = periodic_noise((floor_size, floor_size), rng, beta=2.4)[..., None] * 0.5
    floor = np.concatenate([soil, mixn, grass], axis=2).astype(np.float32)
    bank = to_profile(bank_texture((256, 512), rng), profile)
    canopy = []
    for tex in canopy_textures(4, rng):
        canopy.append(np.concatenate([to_profile(tex[..., :4], profile), tex[..., 4:]], axis=2))
    return TextureSet(
        floor_levels=mip_levels(floor, 5),
        floor_texel_m=0.0125,
        bank_levels=mip_levels(bank, 4),
        bank_texel_m=2.0 / 256,
        bark=[to_profile(t, profile) for t in bark_textures(4, rng)],
        masts=[to_profile(t, profile) for t in mast_textures(rng)],
        stakes=[to_profile(t, profile) for t in stake_textures(np.random.default_rng(_STAKE_TEXTURE_SEED))],
        canopy=canopy,
        clouds=cloud_texture((512, 512), cloud_cover, rng),
        sky_zenith=to_profile(SKY_ZENITH, profile),
        sky_horizon=to_profile(SKY_HORIZON, profile),
        cloud_colour=to_profile(CLOUD, profile),
        haze=to_profile(HAZE, profile),
        wire=to_profile(WIRE, profile),
        leaf_mean=to_profile((LEAF + LEAF_LIGHT) * np.float32(0.5), profile),
        soil_mean=to_profile(SOIL, profile),
    )
