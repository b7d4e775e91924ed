"""2D guidance view: a fluoroscopy image with, per fragment, the Canny edges of its DRR at the registered
pose (in the fragment's colour) and the outline of its planned pose (green), with a legend and a scale bar.

Everything is computed at the detector's resolution, binned down to at most ``MAX_DISPLAY_PX`` pixels a
side. A fragment at pose ``M`` seen through geometry ``G`` projects as the preoperative fragment seen
through ``G.moved(inverse(M))``, so no volume is resampled: each DRR is one ``line_integrals`` call on
the fragment's masked preoperative attenuation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import matplotlib

matplotlib.use("Agg")  # offscreen; the figure is only ever written to a file
import numpy as np
import SimpleITK as sitk
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar
from scipy import ndimage

from fracture_reduction.logic.geometry import apply_transform, invert, voxel_centers
from fracture_reduction.logic.io import atomic_path
from fracture_reduction.logic.projection import CArmGeometry, bin_pixels, hu_to_attenuation, line_integrals
from fracture_reduction.widgets.plan_view import bone_of, fragment_colors, shows_plan
from fracture_reduction.widgets.scene import BONE_COLOR, PLAN_COLOR

MAX_DISPLAY_PX = 512
EDGE_SIGMA_PX = 1.0
EDGE_THRESHOLDS = (0.08, 0.2)   # Canny hysteresis thresholds, fractions of the largest gradient
SILHOUETTE_CHORD_MM = 1.0       # a ray crossing less bone than this is outside the outline
UNFRACTURED_EDGE_COLOR = "#ffe119"  # white edges would vanish on the bright soft tissue


@dataclass
class GuidanceLayers:
    """What the guidance view draws: ``image`` (rows, cols) log-attenuation at display resolution,
    its ``geometry``, and per label boolean ``edges`` (registered DRR) and ``outlines`` (planned pose);
    ``mm_per_pixel``: the pixel size at the fragments' depth (for the scale bar)."""
    image: np.ndarray
    geometry: CArmGeometry
    edges: dict = field(default_factory=dict)
    outlines: dict = field(default_factory=dict)
    mm_per_pixel: float = 1.0


def display_resolution(image: np.ndarray, geometry: CArmGeometry, max_px: int = MAX_DISPLAY_PX):
    """The image and geometry binned by the smallest factor dividing both sides that brings them to at
    most ``max_px`` pixels (unchanged when already small or when no such factor exists)."""
    rows, cols = geometry.shape
    for factor in range(1, max(rows, cols) + 1):
        if rows % factor == 0 and cols % factor == 0 and max(rows, cols) // factor <= max_px:
            return (bin_pixels(image, factor), geometry.downsampled(factor)) if factor > 1 else (image, geometry)
    return image, geometry


def fragment_drr(volume: sitk.Image, mask: np.ndarray, pose, geometry: CArmGeometry) -> np.ndarray:
    """Line integrals of ``volume`` inside ``mask`` (z, y, x) with the fragment moved by ``pose``."""
    masked = sitk.GetImageFromArray(np.where(mask, sitk.GetArrayViewFromImage(volume), 0).astype(np.float32))
    masked.CopyInformation(volume)
    return line_integrals(masked, geometry.moved(invert(np.asarray(pose, dtype=float))))


def canny_edges(drr: np.ndarray, sigma_px: float = EDGE_SIGMA_PX, thresholds=EDGE_THRESHOLDS) -> np.ndarray:
    """Boolean Canny edge map of a DRR, hysteresis thresholds relative to its largest gradient."""
    image = sitk.GetImageFromArray(drr.astype(np.float32))
    gradient = sitk.GetArrayFromImage(sitk.GradientMagnitudeRecursiveGaussian(image, sigma_px))
    peak = float(gradient.max())
    if peak <= 0:
        return np.zeros(drr.shape, bool)
    edges = sitk.CannyEdgeDetection(image, thresholds[0] * peak, thresholds[1] * peak, [sigma_px ** 2] * 2)
    return sitk.GetArrayFromImage(edges) > 0


def outline(silhouette: np.ndarray) -> np.ndarray:
    """The one-pixel boundary of a boolean silhouette (the image border is not a boundary)."""
    return silhouette & ~ndimage.binary_erosion(silhouette, border_value=1)


def guidance_layers(image: np.ndarray, geometry: CArmGeometry, ct: sitk.Image, labels: sitk.Image,
                    poses: dict, planned: dict | None = None, max_px: int = MAX_DISPLAY_PX) -> GuidanceLayers:
    """Edges and outlines of every fragment of ``labels`` (preoperative, on ``ct``'s grid).

    ``poses``: label -> 4x4 preoperative -> intraoperative motion (registration; missing: identity);
    ``planned``: label -> 4x4 preoperative -> planned pose in the intraoperative scene."""
    image, geometry = display_resolution(np.asarray(image, dtype=float), geometry, max_px)
    attenuation = hu_to_attenuation(ct)
    array = sitk.GetArrayViewFromImage(labels)
    present = sorted(int(v) for v in np.unique(array) if v)
    layers = GuidanceLayers(image, geometry)
    colors = fragment_colors(present)
    centroids = []
    for label in present:
        mask = array == label
        pose = np.asarray(poses.get(label, np.eye(4)), dtype=float)
        layers.edges[label] = canny_edges(fragment_drr(attenuation, mask, pose, geometry))
        centroids.append(apply_transform(pose, voxel_centers(labels, mask).mean(0))[0])
        if planned and shows_plan(label, colors, planned, pose):
            chord = fragment_drr(sitk.Cast(labels == label, sitk.sitkFloat32), mask, planned[label], geometry)
            layers.outlines[label] = ndimage.binary_dilation(outline(chord > SILHOUETTE_CHORD_MM))
    depth = float((np.mean(centroids, axis=0) - geometry.source) @ geometry.detector_normal)
    layers.mm_per_pixel = geometry.pixel_size * depth / geometry.source_to_detector_mm
    return layers


def _rgb(color: str) -> np.ndarray:
    return np.array(matplotlib.colors.to_rgb(color))


def overlay(layers: GuidanceLayers, colors: dict[int, str]) -> np.ndarray:
    """RGB (rows, cols, 3) uint8: the fluoroscopy (bone dark, windowed to its 0.5-99.5 percentiles),
    the planned outlines in green, then each label's DRR edges in ``colors[label]``."""
    values = layers.image
    low, high = np.percentile(values[np.isfinite(values)], (0.5, 99.5))
    gray = 1.0 - np.clip((values - low) / (high - low if high > low else 1.0), 0.0, 1.0)
    rgb = np.repeat(np.nan_to_num(gray)[..., None], 3, axis=2)
    for mask in layers.outlines.values():
        rgb[mask] = _rgb(PLAN_COLOR)
    for label, mask in layers.edges.items():
        color = UNFRACTURED_EDGE_COLOR if colors.get(label) == BONE_COLOR else colors.get(label, "red")
        rgb[mask] = _rgb(color)
    return np.round(255 * rgb).astype(np.uint8)


def _scale_bar_mm(width_mm: float) -> float:
    """A round length near a fifth of the image width."""
    candidates = np.array([5, 10, 20, 25, 50, 100, 200])
    return float(candidates[np.argmin(np.abs(candidates - width_mm / 5))])


def render_guidance(layers: GuidanceLayers, path, title: str | None = None, size=(800, 860),
                    overwrite: bool = True) -> str:
    """Write the guidance view as a PNG of ``size`` pixels: overlay, legend and scale bar (at the
    fragments' depth). Fragment colours are those of the 3D plan view."""
    colors = fragment_colors(layers.edges)
    dpi = 100
    figure = Figure(figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi)
    FigureCanvasAgg(figure)
    axes = figure.add_axes((0.02, 0.1, 0.96, 0.84))
    axes.imshow(overlay(layers, colors), interpolation="nearest")
    axes.set_axis_off()
    if title:
        axes.set_title(title, fontsize=11)
    bar_mm = _scale_bar_mm(layers.image.shape[1] * layers.mm_per_pixel)
    axes.add_artist(AnchoredSizeBar(axes.transData, bar_mm / layers.mm_per_pixel, f"{bar_mm:g} mm",
                                    "lower left", pad=0.5, color="black", frameon=True, size_vertical=2))
    handles = [Line2D([], [], color=c, lw=3, label=f"{label} {bone_of(label)}: DRR edges")
               for label, c in sorted(colors.items()) if c != BONE_COLOR]
    if BONE_COLOR in colors.values():
        handles.append(Line2D([], [], color=UNFRACTURED_EDGE_COLOR, lw=3, label="unfractured bone: DRR edges"))
    if layers.outlines:
        handles.append(Line2D([], [], color=PLAN_COLOR, lw=3, label="planned pose"))
    figure.legend(handles=handles, loc="lower center", ncol=min(3, len(handles)), fontsize=8, frameon=False)
    with atomic_path(path, overwrite) as temporary:
        figure.savefig(temporary, dpi=dpi, format="png")
    return str(path)
