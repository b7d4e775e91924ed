"""CT synthesis from bone signed distances, and inpainting of tissue gaps.

The synthetic CT is made so that a threshold alone neither finds the bones nor separates touching
ones: a cortical shell 1-3 mm thick at 1000-1800 HU over a textured trabecular interior at 150-450 HU,
narrow joint spaces of soft tissue, a body of muscle (~40 HU) in a fat layer (~-100 HU) surrounded by
air, partial-volume blur and noise (SD ~15 HU).
"""

from __future__ import annotations

import numpy as np
import SimpleITK as sitk
from scipy import ndimage

AIR_HU, FAT_HU, MUSCLE_HU = -1000.0, -100.0, 40.0


def _coarse_noise(shape, rng, correlation_voxels: float) -> np.ndarray:
    coarse_shape = np.maximum(np.ceil(np.array(shape) / correlation_voxels).astype(int) + 2, 2)
    coarse = ndimage.gaussian_filter(rng.standard_normal(coarse_shape), 1.0)
    return ((coarse - coarse.mean()) / (coarse.std() + 1e-12)).astype(np.float32)


def smooth_field(shape, rng, correlation_voxels: float, where: np.ndarray | None = None) -> np.ndarray:
    """Zero-mean, unit-SD random field correlated over ~``correlation_voxels``: Gaussian noise on a coarse
    grid, interpolated linearly; over the whole ``shape``, or at the voxels ``where`` is true (1D result)."""
    coarse = _coarse_noise(shape, rng, correlation_voxels)
    if where is not None:
        coordinates = np.array(np.nonzero(where), dtype=np.float32) / correlation_voxels
        return ndimage.map_coordinates(coarse, coordinates, order=1)
    coarse_image = sitk.GetImageFromArray(coarse)
    coarse_image.SetSpacing([float(correlation_voxels)] * 3)
    grid = sitk.Image([int(n) for n in shape[::-1]], sitk.sitkFloat32)
    return sitk.GetArrayFromImage(sitk.Resample(coarse_image, grid, sitk.Transform(), sitk.sitkLinear, 0.0))


def texture_tile(rng, size: int = 64, sigma_voxels: float = 0.8) -> np.ndarray:
    """A periodic tile of fine, unit-SD Gaussian texture (trabecular grain), indexed modulo its size."""
    tile = ndimage.gaussian_filter(rng.standard_normal((size, size, size)), sigma_voxels, mode="wrap")
    return (tile / tile.std()).astype(np.float32)


def body_tissue(shape, spacing, bone_mask: np.ndarray, rng) -> np.ndarray:
    """Soft-tissue HU: an elliptic body (muscle with a fat layer and fat streaks) around the bones, air outside."""
    kji = np.argwhere(bone_mask.any(axis=0))  # (y, x) footprint of the bones
    center = kji.mean(0)
    half = (kji.max(0) - kji.min(0)) / 2.0 * spacing[:2][::-1]
    semi_axes = half + rng.uniform(18.0, 26.0)
    y, x = np.ogrid[:shape[1], :shape[2]]
    radius = np.sqrt(((y - center[0]) * spacing[1] / semi_axes[0]) ** 2 +
                     ((x - center[1]) * spacing[0] / semi_axes[1]) ** 2)
    depth = (1.0 - radius) * semi_axes.min()  # approximate depth below the skin, mm
    fat_layer = rng.uniform(8.0, 18.0)
    muscle = np.broadcast_to(depth[None] > fat_layer, shape)
    tissue = np.where(muscle, np.float32(MUSCLE_HU), np.float32(FAT_HU))
    tissue[np.broadcast_to(depth[None] <= 0, shape)] = AIR_HU
    tissue += np.where(muscle, 10.0 * smooth_field(shape, rng, 30.0 / spacing[0]), 0.0).astype(np.float32)
    tissue[muscle & (smooth_field(shape, rng, 10.0 / spacing[0]) > 1.3)] = FAT_HU  # intermuscular fat
    return tissue


def bone_intensity(depth: np.ndarray, where: np.ndarray, spacing: float, rng) -> np.ndarray:
    """HU of bone at the voxels ``where`` (1D), ``depth`` mm below its surface there: a cortical shell
    over a textured trabecular interior."""
    thickness = 2.0 + np.clip(smooth_field(where.shape, rng, 25.0 / spacing, where), -2, 2) * 0.5     # 1-3 mm
    cortical = 1400.0 + np.clip(smooth_field(where.shape, rng, 30.0 / spacing, where), -2, 2) * 200.0  # 1000-1800
    trabecular = 300.0 + np.clip(smooth_field(where.shape, rng, 20.0 / spacing, where), -2, 2) * 60.0  # 180-420
    tile = texture_tile(rng, sigma_voxels=0.8 / spacing)
    kji = np.nonzero(where)
    texture = tile[tuple(index % tile.shape[0] for index in kji)]
    trabecular = np.clip(trabecular + 120.0 * 0.5 * texture, 150.0, 450.0)
    # a smooth step from cortical to trabecular over ~0.7 mm at the shell's inner surface
    weight = 1.0 / (1.0 + np.exp((depth - thickness) / 0.35))
    return (weight * cortical + (1.0 - weight) * trabecular).astype(np.float32)


def synthesize_ct(distances: dict[int, np.ndarray], labels: sitk.Image, rng,
                  noise_sd_hu: float = 15.0, blur_mm: float = 0.6) -> sitk.Image:
    """A CT (int16 HU, on ``labels``' grid) from each bone's signed distance array (mm, negative inside)."""
    spacing = np.array(labels.GetSpacing())
    union = np.minimum.reduce(list(distances.values()))
    shape = union.shape
    ct = body_tissue(shape, spacing, union < 0, rng)
    near_bone = union < spacing.min()
    occupancy = np.clip(0.5 - union[near_bone] / spacing.min(), 0.0, 1.0)  # anti-aliased bone fraction
    bone = bone_intensity(np.maximum(-union[near_bone], 0.0), near_bone, float(spacing.min()), rng)
    ct[near_bone] += occupancy * (bone - ct[near_bone])
    ct = ndimage.gaussian_filter(ct, blur_mm / spacing[::-1])
    ct += rng.standard_normal(shape, dtype=np.float32) * np.float32(noise_sd_hu)
    image = sitk.GetImageFromArray(np.clip(np.round(ct), -1024, 3071).astype(np.int16))
    image.CopyInformation(labels)
    return image


def inpaint(values: np.ndarray, hole: np.ndarray, spacing, sigma_mm: float = 4.0, passes: int = 3,
            sources: np.ndarray | None = None) -> np.ndarray:
    """Fill ``hole`` voxels of ``values`` from the surrounding tissue by normalised convolution.

    Each pass replaces hole voxels by the Gaussian-weighted mean of the known voxels around them, which
    interpolates the surrounding tissue smoothly across the gap (the study's linear interpolation).
    ``sources``: the voxels to interpolate from (default: all outside the hole)."""
    sigma = sigma_mm / np.asarray(spacing, dtype=float)[::-1]
    known = (~hole if sources is None else sources & ~hole).astype(np.float32)
    filled = np.where(hole, 0.0, values).astype(np.float32)
    for _ in range(passes):
        weight = ndimage.gaussian_filter(known, sigma)
        estimate = ndimage.gaussian_filter(filled * known, sigma) / np.maximum(weight, 1e-6)
        newly = hole & (weight > 1e-3)
        filled = np.where(newly, estimate, filled)
        known = np.maximum(known, newly.astype(np.float32) * 0.5)
        sigma = sigma * 2.0
    return filled
