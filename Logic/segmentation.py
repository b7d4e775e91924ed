"""Fragment segmentation from seed points (source study section 3.1, Eqs. 1-2), and the baseline.

``segment(ct, seeds, method="cmf" | "region-grow")`` labels every seeded fragment of a CT at once;
``segment_files`` is the same from and to files (the ``segment`` command).

**CMF (default).** The N-label convex relaxation of Eq. (1) - labels: background and one per seeded
fragment - solved by Yuan et al.'s continuous max-flow (primal-dual augmented Lagrangian: source flow
``ps``, sink flows ``p_i <= C_i``, spatial flows ``|q_i| <= alpha``, multipliers ``u_i``; arg-max of u):

- ``C_background = D1 = P(bone | HU)``: the posterior of bone from the two-component (trabecular,
  cortical) Gaussian mixture of bone HU against the soft-tissue mixture (fat, muscle), fitted on atlas CTs
  and shipped in ``Resources/bone_intensity_model.json`` (``Resources/tools/fit_bone_intensity.py``
  refits it), made non-decreasing in HU. Two refinements: the trabecular component is re-estimated from
  the HU around the seeds (:func:`adapt_to_seeds`: bone density varies between patients), and a voxel
  beside soft tissue and dense cortex counts as bone only if it is at least half bone by its HU
  (:func:`partial_volume_probability`: the halo that blurring spreads around the cortex is not bone).
- ``C_n = beta * D2n``, ``D2n = 1 - exp(-T_n / L)``: ``T_n`` is the gradient-weighted geodesic distance
  from label n's seeds by fast marching (SimpleITK) through the bone-like voxels, with local cost
  ``exp(|grad I_w| / s_w)``: ``I_w`` is the CT clipped to [soft tissue mean, trabecular mean + k SD]
  HU (``k = distance_window_sd``, 2), so crossing from bone into a gap of soft tissue (a fracture line, a
  joint space) is dear, and so is crossing the dense ridge where two fragments press together (a contact
  shows no gap, but is brighter than trabecular bone), while the cortex / trabecular transition inside a
  bone costs little (the cortex is clipped at the window's top; if a seed lies above the top, on dense
  cortex, the window stops at the trabecular mean, as its front could not leave the seed cheaply);
  ``s_w = distance_gradient_scale`` (15 HU/mm), ``L = distance_scale_mm`` (20 mm). Near its seeds a
  fragment is cheap; far from every seed ``D2n -> 1``, the bone / background decision becomes
  ``P(bone) > beta`` (even odds for beta = 0.5) and which fragment a voxel joins is left to the
  regulariser, which cuts where the boundary is short and on an edge.
  Every fragment competes wherever its front arrives (``contest_margin_mm`` unlimited by default): a
  fragment touching another over a contact patch is reached by the other's front too, and a margin on T
  made it no candidate in the far part of its own bone, which then went wholesale to the neighbour.
- Regulariser ``gamma * g |grad u_n|`` with Eq. (2), ``g = 1 + exp(-|grad I| / s)``: ``|grad I|`` is the
  gradient magnitude (HU/mm) of the CT smoothed by a Gaussian of ``gradient_sigma_mm`` (1 mm) and
  ``s = gradient_scale`` (100 HU/mm: noise and texture give g near 2, a cortical edge g near 1). The costs
  are dimensionless and carry ``data_weight`` (16) per mm: ``alpha = gamma * g / data_weight`` mm, the
  scale at which gamma = 3 removes specks and fills pits without eroding a 2 mm plate of bone.

**Bones first.** The geodesic's window has to differ with the pair of labels that meet: where two
bones press together (a sacroiliac joint, the symphysis) the dense ridge is the only sign of the
border, while a contact between two fragments of one bone shows bare trabecular bone and a dense ridge
there would trap a front. So when the seeds name fragments of more than one bone (PENGWIN labels: 1-10,
11-20, 21-30 are one bone each) and some bone is broken, the bones are separated first, each seeded
with all its fragments' seeds, under the wide window (each click starts its front from the bone around
it, ``bone_seed_release_mm``, as a click on dense cortex or on the steep edge of the cortex could not
leave it cheaply) and with a competition term that keeps the nearer bone preferred where D2 has
saturated (``bone_competition``). Each coarse voxel of that geodesic takes the dearest local cost of its
fine voxels (``bone_fine_barriers``): a 1 mm joint gap, or the ridge where a dislocated pubis presses on
the other, nearly vanishes in a 2 mm block mean, and the bones stage then gave pieces of one bone to
its neighbour across a sacroiliac joint or the symphysis, the largest Hausdorff distances of the
benchmark (session 13, benchmarks/results/segmentation.md). Where two cortices press together the
wide window shows one clipped plateau, along which a front ran from one bone into a thin plate of the
other; but their meeting shows as a thin sheet darker than both (about 600 HU between cortices of 1300),
so the bones stage's local cost also grows with the :func:`valley_depth` (``bone_valley_hu``,
``valley_scale_hu``; session 20), on top of the gradient's cost, which an edge beside the valley may
already have taken to its cap (``valley_cap``; session 31). At the symphysis a click next to the
contact lets one innominate's front into the other's pubic ramus before that bone's own front arrives
along it, so each innominate also pays for lying more than ``bone_midline_mm`` past the mid-sagittal
plane, which is estimated from the pointwise labelling (:func:`midline_costs`; also when all labels are
solved at once; session 21); where it pays, it takes no piece cut loose from the other's seeds either
(:func:`keep_seeded_components`; session 26).
Then each broken bone's fragments are separated inside that bone alone, under the window that stops at
the trabecular mean (``bones_first``, :func:`cmf_segment_array`), where the front also pays for the
valley between two fragments' pressed cortices, each coarse block for its deepest fine one
(``fragment_valleys``; session 25: clicks of two fragments at their contact otherwise left the regulariser
to cut one of them off near its click), counted only where bone goes on 3 mm past it along the axis it
dips across (``fragment_valley_solid_mm``; session 26): the marrow of a thin wing, darker than the wing's
two cortices, is no contact.
After the solve each label takes back the bone (by D1, partial-volume rule included) that it reaches
within ``reclaim_mm`` (120 mm in face steps; :func:`grow_rim`): the thin plates and tips (a wing of the
ilium, a spine of a fragment) that the regulariser shaved off, which set the Hausdorff distance of most
fragments (benchmarks/results/segmentation.md, session 12; 6 mm until session 22 left strips of thin
plate up to 33 mm long, joined to their fragment by a narrow neck; 30 until session 23 left a wing's
plate 64 mm across; 60 until session 24 stopped short of a piece that the bones stage had cut loose
12 mm from its bone). Bone that fragments of one bone both reach goes to the first to arrive (session
23; it stayed background before); bone that two bones reach stays background, unless the max-flow gave
it to one of them and only the connectivity rule took it away (a piece cut loose from its seeds,
``reclaim_detached``; session 24): that bone takes it. Nor does an innominate contest bone past the
midline prior's ramp (``bone_midline_mm`` + ``midline_ramp_mm``) on the other's side: there the other
takes it (session 30: case_001's right pubic body, 10-56 mm right of the plane, stayed background
because the left innominate reached it across the symphysis too; a bar from 5 mm on took a fragment
pushed inwards from its own bone). Option ``rim_mm`` then
lets each label take the bone-like partial-volume rim it reaches, the convention of clinical
annotations; off, as the simulator's labels hold the voxels at least half bone.

It is solved coarse to fine, on narrow bands, in physical units (spacing, origin and direction of the
CT honoured): on a grid of about 2 mm wherever labels compete (a fragment wherever its front arrives, or
within ``contest_margin_mm`` of the nearest fragment's T if set; background next to the pointwise bone
surface), then at
the CT's resolution within a coarse voxel of the coarse boundaries (two inside the bone for fracture
lines), and where the CT looks like soft tissue inside the coarse bone. Each label's flows live only
where it is a candidate; its known neighbours enter as boundary terms. Iterations stop when the flow
residual stops falling; they run as compiled loops (numba) over label-nodes, edges and voxels, shared
out among the cores. Each label then keeps the pieces connected to its seeds (an orphan joins the
fragment it touches most, unless the midline prior bars that one there). Last, after the reclaim
(:func:`grow_rim`), each label takes the background it encloses within its slices in two of the three
orientations (:func:`fill_cavities`): marrow as dark as soft tissue, also where it opens through a gap
in the cortex, but not a channel such as the sacral canal.

The result reports what the user should check (``info["warnings"]``): a label under ``SPECK_ML``, and a
click whose own label holds less than half the labelled bone within 2 mm of it (:func:`overruled_clicks`):
its neighbour took the bone around it, which happens where two fragments press together without an image
gap and the clicks on both sides lie close to the contact (session 27: 3 of the benchmark's 350 clicks,
all in the two cases where such a swap sets a fragment's Hausdorff distance above 15 mm).

**Region-grow (baseline, Fornaro et al. 2010).** Adaptive (Otsu) threshold of cortical bone in the region
of interest, region growing of trabecular bone from it (HU above a threshold adapted to the seeds'
surroundings, connected to the cortex), hole filling, then graph-cut separation of the fragments from one
seed each, or from every click with ``one_seed=False`` (a min-cut whose edges are cheap through dark
voxels - joint spaces, fracture gaps - with a weak distance-to-seed term, solved on a 2 mm grid with the
same max-flow code).

Bad input raises :class:`InputError` with one line: a seed outside the image or in air (< -500 HU), one
voxel seeded with two labels, a label without seeds, a label that comes out empty (e.g. seeded only in
soft tissue: seeds are hard constraints only where the CT is denser than soft tissue).

Arrays are indexed [z, y, x]; ``spacing`` arguments are (x, y, z) mm as ``sitk.Image.GetSpacing()``.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from dataclasses import dataclass, field

import numba
import numpy as np
import SimpleITK as sitk
from scipy import ndimage

from . import io
from .errors import InputError
from .geometry import bounding_box, physical_to_continuous_index
from .parallel import concurrently
from .simulation.anatomy import FRAGMENT_BASE, LEFT_INNOMINATE, RIGHT_INNOMINATE
from .timing import StageTimer

log = logging.getLogger(__name__)
SPECK_ML = 1.0  # a label smaller than this is reported: its seeds did not claim their fragment
OVERRULED_RADIUS_MM = 2.0  # a click is reported when its label holds less than OVERRULED_SHARE ...
OVERRULED_SHARE = 0.5      # ... of the labelled voxels this close to it (overruled_clicks)
CAVITY_ORIENTATIONS = 2     # background a label encloses in this many of 3 slice orientations is its cavity

METHODS = ("cmf", "region-grow")
AIR_HU = -500.0
HU_RANGE = (-1024, 3071)
BIG_COST = 1e3  # a label excluded at a voxel (its flow is unbounded, so its u goes to 0)


def _decade(label) -> int:
    """The bones stage's label of a fragment label: its PENGWIN decade (1-10 -> 1, 11-20 -> 2, ...). Not
    :func:`~fracture_reduction.logic.simulation.anatomy.bone_of_fragment`: segmentation takes labels up to
    255, and groups those above 30 by their decade too."""
    return (int(label) - 1) // 10 + 1


def _labels_by_decade(labels) -> dict[int, list]:
    """``labels`` grouped by :func:`_decade`, in their order: {decade: [labels of that bone]}."""
    groups = {}
    for label in labels:
        groups.setdefault(_decade(label), []).append(label)
    return groups


# the decades of the two innominates, whose labels the midline prior keeps apart
LEFT_DECADE = _decade(FRAGMENT_BASE[LEFT_INNOMINATE])
RIGHT_DECADE = _decade(FRAGMENT_BASE[RIGHT_INNOMINATE])


# --- intensity model (D1) -----------------------------------------------------------------------

@dataclass(frozen=True)
class IntensityModel:
    """Gaussian mixtures of bone HU (trabecular, cortical) and of the soft tissue around bone.

    Each mixture is a list of ``(weight, mean_hu, sd_hu)``; ``bone_prior`` is the fraction of bone in
    the band of ``band_mm`` around the bone surface where the tissue was sampled."""
    bone: tuple
    tissue: tuple
    bone_prior: float
    band_mm: float = 3.0
    source: dict = field(default_factory=dict, compare=False)

    @property
    def soft_tissue(self) -> tuple:
        """(weight, mean, sd) of the main soft-tissue component (muscle around the pelvis)."""
        return max(self.tissue, key=lambda c: c[0])

    @property
    def trabecular(self) -> tuple:
        return min(self.bone, key=lambda c: c[1])

    @property
    def cortical(self) -> tuple:
        return max(self.bone, key=lambda c: c[1])

    def to_json(self) -> dict:
        names = ("trabecular", "cortical")
        return {"format": "fracture-reduction bone intensity model", "version": 1,
                "bone": [{"name": names[k] if k < 2 else f"bone_{k}", "weight": w, "mean_hu": m, "sd_hu": s}
                         for k, (w, m, s) in enumerate(self.bone)],
                "tissue": [{"weight": w, "mean_hu": m, "sd_hu": s} for w, m, s in self.tissue],
                "bone_prior": self.bone_prior, "band_mm": self.band_mm, "source": self.source}

    @classmethod
    def from_json(cls, document: dict) -> "IntensityModel":
        def mixture(items):
            return tuple((float(c["weight"]), float(c["mean_hu"]), float(c["sd_hu"])) for c in items)
        return cls(mixture(document["bone"]), mixture(document["tissue"]), float(document["bone_prior"]),
                   float(document.get("band_mm", 3.0)), document.get("source", {}))


def load_intensity_model(path=None) -> IntensityModel:
    """The shipped model (``Resources/bone_intensity_model.json``) or the one at ``path``."""
    if path is None:
        from fracture_reduction.resources import resource_path
        path = resource_path("bone_intensity_model.json")
    document = io.read_json(path)
    try:
        return IntensityModel.from_json(document)
    except (KeyError, TypeError, ValueError) as error:
        raise InputError(f"{path}: not a bone intensity model ({error})") from None


def fit_gaussian_mixture(values, means, sds, iterations: int = 200, tolerance: float = 1e-7) -> tuple:
    """1D Gaussian mixture by EM over the integer-HU histogram of ``values``, from initial ``means`` /
    ``sds``; returns ``((weight, mean, sd), ...)`` sorted by mean."""
    values = np.rint(np.asarray(values, float)).astype(np.int64)
    lo = values.min()
    counts = np.bincount(values - lo).astype(float)
    x = np.arange(len(counts), dtype=float) + lo
    keep = counts > 0
    x, counts = x[keep], counts[keep]
    k = len(means)
    weights = np.full(k, 1.0 / k)
    means, sds = np.asarray(means, float).copy(), np.asarray(sds, float).copy()
    previous = -np.inf
    for _ in range(iterations):
        log_density = (np.log(weights)[:, None] - np.log(sds)[:, None]
                       - 0.5 * ((x[None] - means[:, None]) / sds[:, None]) ** 2)
        top = log_density.max(0)
        responsibility = np.exp(log_density - top)
        total = responsibility.sum(0)
        responsibility /= total
        likelihood = float(np.sum(counts * (np.log(total) + top)))
        mass = responsibility @ counts
        weights = mass / mass.sum()
        means = (responsibility * x) @ counts / mass
        sds = np.sqrt(np.maximum((responsibility * (x[None] - means[:, None]) ** 2) @ counts / mass, 1.0))
        if abs(likelihood - previous) <= tolerance * abs(likelihood):
            break
        previous = likelihood
    order = np.argsort(means)
    return tuple((float(weights[i]), float(means[i]), float(sds[i])) for i in order)


def fit_intensity_model(bone_hu, tissue_hu, bone_prior: float, band_mm: float, source=None) -> IntensityModel:
    """Fit the bone mixture (trabecular, cortical) and the soft-tissue mixture around bone (fat, muscle)
    from HU samples."""
    bone = fit_gaussian_mixture(bone_hu, [300.0, 1200.0], [100.0, 200.0])
    tissue = fit_gaussian_mixture(tissue_hu, [-100.0, 40.0], [30.0, 30.0])
    return IntensityModel(bone, tissue, float(bone_prior), float(band_mm), source or {})


def intensity_samples(labels: np.ndarray, ct: np.ndarray, spacing, band_mm: float = 4.0, halo_mm: float = 1.5,
                      bone_values=(1, 2, 3)) -> tuple[np.ndarray, np.ndarray, float]:
    """HU samples of one atlas subject: all bone voxels (``labels`` in ``bone_values``), the body's
    soft tissue between ``halo_mm`` and ``band_mm`` outside the bone surface (beyond the partial-volume
    halo, which :func:`partial_volume_probability` handles), and the bone fraction of the band of
    ``band_mm`` on both sides of the surface.

    ``labels`` and ``ct`` are arrays [z, y, x] on one grid (spacing (x, y, z) mm); other labels (the
    lumbar spine, 4) are left out of both samples."""
    bone = np.isin(labels, bone_values)
    other = (labels > 0) & ~bone
    sampling = np.asarray(spacing, float)[::-1]
    outside = ndimage.distance_transform_edt(~bone, sampling=sampling)
    inside = ndimage.distance_transform_edt(bone, sampling=sampling)
    body = ct > AIR_HU
    near = ~bone & ~other & body & (outside <= band_mm)
    tissue = near & (outside > halo_mm)
    bone_band = bone & (inside <= band_mm)
    prior = np.count_nonzero(bone_band) / max(1, np.count_nonzero(bone_band) + np.count_nonzero(near))
    return ct[bone].astype(np.float32), ct[tissue].astype(np.float32), float(prior)


def adapt_to_seeds(model: IntensityModel, ct: np.ndarray, seeds_kji: dict, spacing,
                   radius_mm: float = 5.0, minimum: int = 200) -> IntensityModel:
    """The model with its trabecular component re-estimated from the CT around the seeds.

    Bone density varies between patients (an osteoporotic pelvis's trabecular bone can sit at 150 HU,
    half the atlas's): the HU within ``radius_mm`` of the seeds that lie in bone (:func:`hard_seeds`),
    above the soft-tissue level, give the component's mean and SD robustly (median, 1.4826 MAD; the SD
    kept within 30 HU and twice the atlas's); the cortical component and the tissue are kept. With fewer
    than ``minimum`` voxels the model is returned unchanged."""
    voxels = [v for v in hard_seeds(ct, seeds_kji, model).values() if len(v)]
    if not voxels:
        return model
    sample = _ball_around(np.concatenate(voxels), radius_mm, spacing, ct.shape)
    values = ct[tuple(sample.T)].astype(float)
    _, tissue_mean, tissue_sd = model.soft_tissue
    values = values[values > tissue_mean + 2.0 * tissue_sd]
    if len(values) < minimum:
        return model
    weight, _, atlas_sd = model.trabecular
    median = float(np.median(values))
    sd = float(np.clip(1.4826 * np.median(np.abs(values - median)), 30.0, 2.0 * atlas_sd))
    bone = tuple(sorted([(weight, median, sd)] + [c for c in model.bone if c != model.trabecular],
                        key=lambda c: c[1]))
    return IntensityModel(bone, model.tissue, model.bone_prior, model.band_mm,
                          dict(model.source, adapted={"trabecular_mean_hu": median, "trabecular_sd_hu": sd}))


def _ball_around(voxels: np.ndarray, radius_mm: float, spacing, shape) -> np.ndarray:
    """The distinct voxel indices [z, y, x] within ``radius_mm`` of any of ``voxels`` (k, 3), inside
    ``shape`` (spacing (x, y, z) mm)."""
    spacing_zyx = np.asarray(spacing, float)[::-1]
    reach = np.floor(radius_mm / spacing_zyx).astype(int)
    offsets = np.stack(np.meshgrid(*[np.arange(-r, r + 1) for r in reach], indexing="ij"), -1).reshape(-1, 3)
    offsets = offsets[np.linalg.norm(offsets * spacing_zyx, axis=1) <= radius_mm]
    ball = (np.asarray(voxels).reshape(-1, 3)[:, None, :] + offsets[None]).reshape(-1, 3)
    return np.unique(ball[np.all((ball >= 0) & (ball < shape), axis=1)], axis=0)


def _mixture_density(hu: np.ndarray, mixture) -> np.ndarray:
    density = np.zeros(hu.shape)
    for weight, mean, sd in mixture:
        density += weight / (sd * np.sqrt(2 * np.pi)) * np.exp(-0.5 * ((hu - mean) / sd) ** 2)
    return density


def bone_probability_table(model: IntensityModel) -> np.ndarray:
    """P(bone | HU) for every integer HU of ``HU_RANGE`` (index ``hu - HU_RANGE[0]``), float32.

    Forced non-decreasing in HU: denser than a bone-like value is at least as bone-like (the two
    mixtures' tails would otherwise cross again far from the data)."""
    hu = np.arange(HU_RANGE[0], HU_RANGE[1] + 1, dtype=float)
    bone = model.bone_prior * _mixture_density(hu, model.bone)
    tissue = (1.0 - model.bone_prior) * _mixture_density(hu, model.tissue)
    posterior = bone / np.maximum(bone + tissue, 1e-300)
    posterior[hu < min(m for _, m, _ in model.tissue)] = 0.0
    return np.maximum.accumulate(posterior).astype(np.float32)


def bone_probability(hu: np.ndarray, model: IntensityModel | None = None, table=None) -> np.ndarray:
    """D1: P(bone | HU) of an array of HU values (float32, same shape)."""
    table = bone_probability_table(model or load_intensity_model()) if table is None else table
    index = np.clip(np.rint(hu), HU_RANGE[0], HU_RANGE[1]).astype(np.int32) - HU_RANGE[0]
    return table[index]


# --- image features (g, D2) ---------------------------------------------------------------------

def _image(array: np.ndarray, spacing) -> sitk.Image:
    image = sitk.GetImageFromArray(array)
    image.SetSpacing([float(s) for s in spacing])
    return image


def gradient_magnitude(array: np.ndarray, spacing, sigma_mm: float = 1.0) -> np.ndarray:
    """|grad I| in HU/mm (float32) of ``array`` [z, y, x] (spacing (x, y, z) mm) smoothed by a Gaussian of
    ``sigma_mm``: each axis' Gaussian derivative over its spacing, scaled so that a ramp's slope comes out
    exact (a sampled derivative kernel of a sigma near one voxel answers a ramp about 1% short)."""
    spacing_zyx = np.asarray(spacing, float)[::-1]
    sigma = sigma_mm / spacing_zyx  # voxels
    values = np.asarray(array, np.float32)

    def squared_derivative(axis):
        radius = int(4.0 * sigma[axis] + 0.5)  # scipy's kernel radius at truncate = 4
        slope = ndimage.gaussian_filter1d(np.arange(2.0 * radius + 1), sigma[axis], order=1)[radius]
        order = [0, 0, 0]
        order[axis] = 1
        # scipy's separable filters cost two thirds of ITK's recursive Gaussian derivatives here
        derivative = ndimage.gaussian_filter(values, sigma, order=order, output=np.float32)
        return (derivative / np.float32(spacing_zyx[axis] * slope)) ** 2

    # scipy's filters release the GIL: the three axes run on the cores at once
    first, second, third = concurrently([functools.partial(squared_derivative, axis) for axis in range(3)])
    return np.sqrt(first + second + third)


def edge_weight(gradient: np.ndarray, scale_hu_per_mm: float) -> np.ndarray:
    """Eq. (2): g = 1 + exp(-|grad I| / s), in (1, 2]; low on edges, 2 in flat regions."""
    return (1.0 + np.exp(-gradient / np.float32(scale_hu_per_mm))).astype(np.float32)


def geodesic_distance(speed: np.ndarray, spacing, seeds_kji: np.ndarray, stop: float = np.inf) -> np.ndarray:
    """Arrival time (mm-equivalent) of a front leaving ``seeds_kji`` (k, 3 voxel indices [z, y, x]) with
    local ``speed`` (array [z, y, x], 0 = impassable), by SimpleITK's fast marching; ``inf`` where the
    front does not reach (or beyond ``stop``)."""
    marcher = sitk.FastMarchingImageFilter()
    marcher.SetTrialPoints([tuple(int(v) for v in p[::-1]) for p in np.atleast_2d(seeds_kji)])
    if np.isfinite(stop):
        marcher.SetStoppingValue(float(stop))
    arrival = sitk.GetArrayFromImage(marcher.Execute(_image(np.asarray(speed, np.float32), spacing)))
    arrival[arrival > 1e30] = np.inf
    if np.isfinite(stop):
        arrival[arrival > stop] = np.inf
    return arrival


# --- continuous max-flow on a narrow band -------------------------------------------------------

@dataclass
class BandGraph:
    """All labels' domains stacked: label-node ``j`` is band voxel ``node[j]`` of label ``label_index[j]``.

    Edges join face neighbours of one label's domain: edge e runs from node ``tail[e]`` to ``head[e]``
    with ``weight[e]`` = 1 / spacing along it (grad u on e = weight (u[head] - u[tail])), ordered by
    tail. Node j's edges are ``node_edges[node_edge_start[j]:node_edge_start[j + 1]]``, with
    ``node_edge_sign`` = +weight where j is the tail and -weight where it is the head (so div q = sum
    sign q = -grad^T q). Band voxel v's label-nodes are ``voxel_nodes[voxel_start[v]:voxel_start[v + 1]]``.
    ``boundary`` [label-node] holds the regulariser's pull of the voxels outside a domain (their u is
    known), to be added to the costs per unit of alpha."""
    node: np.ndarray
    label_index: np.ndarray
    tail: np.ndarray
    head: np.ndarray
    weight: np.ndarray
    node_edge_start: np.ndarray
    node_edges: np.ndarray
    node_edge_sign: np.ndarray
    voxel_start: np.ndarray
    voxel_nodes: np.ndarray
    boundary: np.ndarray
    band_size: int
    step: float


def band_graph(band_flat: np.ndarray, domains: list[np.ndarray], shape, spacing,
               known: np.ndarray | None = None) -> BandGraph:
    """Build the stacked graph. ``band_flat``: sorted flat indices (into an array of ``shape`` [z, y, x])
    of the band voxels; ``domains[i]``: boolean over the band, where label i is solved.

    ``known`` (label-index array of ``shape``) gives u outside the domains: a neighbour outside label i's
    domain has u_i = [known == i] if it is outside the band, else 0. Each such face adds
    ``(1 - 2 u_i) / h`` to ``boundary`` (the exact anisotropic term alpha |u_i(x) - u_i(y)| / h, linear
    in u_i(x) since u_i(y) is 0 or 1); image borders are free (Neumann)."""
    spacing_zyx = np.asarray(spacing, float)[::-1]
    band_flat = np.ascontiguousarray(band_flat, np.int64)
    known_flat = np.zeros(0, np.int64) if known is None else known.ravel()
    node, label_index, tail, head, weight, boundary = _band_nodes_and_edges(
        band_flat, np.ascontiguousarray(np.stack(domains), np.bool_), np.array(shape, np.int64), spacing_zyx,
        known_flat, known is not None)
    node_edge_start, node_edges, node_edge_sign = _incidence(tail, head, weight, len(node))
    voxel_start, voxel_nodes, _ = _incidence(node, np.zeros(0, np.int64), np.ones(len(node), np.float32),
                                             len(band_flat))
    # step below 2 / ||grad||^2 = 2 / (4 sum 1/h^2) (Yuan et al. use 0.11 at unit spacing)
    step = 0.33 / float(np.sum(1.0 / spacing_zyx ** 2))
    return BandGraph(node, label_index, tail, head, weight, node_edge_start, node_edges, node_edge_sign,
                     voxel_start, voxel_nodes, boundary, len(band_flat), step)


@numba.njit(cache=True)
def _band_nodes_and_edges(band_flat, domains, shape, spacing_zyx, known, has_known):
    """The label-nodes (label by label, band order), their edges to the + face neighbour in their label's
    domain (ordered by tail, then axis) and each node's boundary pull, as :func:`band_graph` describes."""
    labels, band = domains.shape
    total = 0
    for i in range(labels):
        for v in range(band):
            total += domains[i, v]
    node = np.empty(total, np.int64)
    label_index = np.empty(total, np.int32)
    boundary = np.zeros(total, np.float32)
    tail = np.empty(3 * total, np.int64)
    head = np.empty(3 * total, np.int64)
    weight = np.empty(3 * total, np.float32)
    strides = np.array([shape[1] * shape[2], shape[2], 1], np.int64)
    in_band = np.zeros(shape[0] * shape[1] * shape[2], np.bool_)
    for v in range(band):
        in_band[band_flat[v]] = True
    position = np.full(shape[0] * shape[1] * shape[2], -1, np.int64)  # label-node of a voxel in this domain
    count, edges = 0, 0
    for i in range(labels):
        first = count
        for v in range(band):
            if domains[i, v]:
                position[band_flat[v]] = count
                node[count] = v
                label_index[count] = i
                count += 1
        for n in range(first, count):
            flat = band_flat[node[n]]
            pull = np.float32(0.0)
            for axis in range(3):
                coordinate = (flat // strides[axis]) % shape[axis]
                for sign in (1, -1):
                    if (sign > 0 and coordinate == shape[axis] - 1) or (sign < 0 and coordinate == 0):
                        continue
                    neighbour = flat + sign * strides[axis]
                    other = position[neighbour]
                    if other >= 0:
                        if sign > 0:
                            tail[edges], head[edges] = n, other
                            weight[edges] = np.float32(1.0 / spacing_zyx[axis])
                            edges += 1
                    elif has_known:
                        value = 1.0 if not in_band[neighbour] and known[neighbour] == i else 0.0
                        pull += np.float32((1.0 - 2.0 * value) / spacing_zyx[axis])
            boundary[n] = pull
        for n in range(first, count):
            position[band_flat[node[n]]] = -1
    return node, label_index, tail[:edges], head[:edges], weight[:edges], boundary


@numba.njit(cache=True)
def _incidence(first_end, second_end, weight, count):
    """CSR rows (``count`` + 1 starts, entries, signs) of the items that each of ``count`` owners holds:
    item e is held by ``first_end[e]`` with sign +weight[e] and, for the items of ``second_end``, by
    ``second_end[e]`` with -weight[e]; in a row the first ends' items come first, each in item order."""
    starts = np.zeros(count + 1, np.int64)
    for owner in first_end:
        starts[owner + 1] += 1
    for owner in second_end:
        starts[owner + 1] += 1
    for j in range(count):
        starts[j + 1] += starts[j]
    cursor = starts[:-1].copy()
    entries = np.empty(starts[count], np.int64)
    signs = np.empty(starts[count], np.float32)
    for e in range(first_end.shape[0]):
        k = cursor[first_end[e]]
        entries[k] = e
        signs[k] = weight[e]
        cursor[first_end[e]] += 1
    for e in range(second_end.shape[0]):
        k = cursor[second_end[e]]
        entries[k] = e
        signs[k] = -weight[e]
        cursor[second_end[e]] += 1
    return starts, entries, signs


def continuous_max_flow(graph: BandGraph, costs: np.ndarray, alpha: np.ndarray, u0: np.ndarray | None = None,
                        cc: float = 0.3, max_iterations: int = 300, tolerance: float = 1e-4,
                        patience: int = 4, check_every: int = 5) -> tuple[np.ndarray, dict]:
    """Yuan et al.'s continuous max-flow for the Potts model on ``graph``.

    ``costs``, ``alpha``, ``u0`` are per label-node (float32, ``len(graph.node)``): the label's cost
    ``C_i(x)``, the flow bound ``alpha(x)`` and an initial labelling function. Every ``check_every``
    iterations the mean flow residual ``|div q_i - ps + p_i|`` is measured; the loop stops when it is
    below ``tolerance`` or has not fallen by 1% in ``patience`` checks. Returns ``u`` per label-node and
    ``{"iterations", "residual"}``."""
    node = graph.node
    count = np.diff(graph.voxel_start).astype(np.float32)
    costs = np.ascontiguousarray(costs, np.float32)
    alpha = np.ascontiguousarray(alpha, np.float32)
    ps = np.full(graph.band_size, np.inf, np.float32)
    np.minimum.at(ps, node, costs)  # the source saturates the cheapest sink (Yuan et al.)
    p = ps[node].copy()
    u = np.zeros_like(costs) if u0 is None else u0.astype(np.float32).copy()
    q = np.zeros(len(graph.tail), np.float32)
    div = np.zeros_like(costs)
    shift = (np.float32(1.0 / cc) / count).astype(np.float32)
    best, stalled, error, iteration = np.inf, 0, np.inf, 0
    while iteration < max_iterations:
        steps = min(check_every, max_iterations - iteration)
        error = _max_flow_iterations(steps, node, graph.tail, graph.head, graph.weight, graph.node_edge_start,
                                     graph.node_edges, graph.node_edge_sign, graph.voxel_start, graph.voxel_nodes,
                                     costs, alpha, count, shift, np.float32(graph.step), np.float32(cc),
                                     ps, p, u, q, div, np.empty_like(costs), np.empty_like(costs))
        iteration += steps
        if error < best * 0.99:
            best, stalled = error, 0
        else:
            stalled += 1
        if error < tolerance or stalled >= patience:
            break
    return u, {"iterations": iteration, "residual": float(error)}


@numba.njit(cache=True, fastmath=True, parallel=True)
def _max_flow_iterations(steps, node, tail, head, weight, node_edge_start, node_edges, node_edge_sign,
                         voxel_start, voxel_nodes, costs, alpha, count, shift, step, cc,
                         ps, p, u, q, div, work, scale):
    """``steps`` iterations of :func:`continuous_max_flow` in place (ps per band voxel; p, u, div per
    label-node; q per edge): a gradient step on the spatial flows q, their projection onto |q| <= alpha,
    the sink flows p <= C, the source flow ps, and the multiplier update u -= cc (div q - ps + p).
    Each loop runs over nodes, edges or voxels in parallel. Returns the last mean |residual|."""
    inverse_cc = np.float32(1.0) / cc
    nodes, edges, voxels = node.shape[0], tail.shape[0], ps.shape[0]
    error = 0.0
    for _ in range(steps):
        for j in numba.prange(nodes):
            work[j] = div[j] + p[j] - ps[node[j]] - u[j] * inverse_cc
        for e in numba.prange(edges):
            q[e] += step * weight[e] * (work[head[e]] - work[tail[e]])
        for j in numba.prange(nodes):  # |q| at the node: half the squares of its edges' flows
            total = np.float32(0.0)
            for k in range(node_edge_start[j], node_edge_start[j + 1]):
                total += q[node_edges[k]] * q[node_edges[k]]
            scale[j] = min(alpha[j] / max(np.sqrt(np.float32(0.5) * total), np.float32(1e-12)), np.float32(1.0))
        for e in numba.prange(edges):
            q[e] *= np.float32(0.5) * (scale[tail[e]] + scale[head[e]])
        for j in numba.prange(nodes):
            total = np.float32(0.0)
            for k in range(node_edge_start[j], node_edge_start[j + 1]):
                total += node_edge_sign[k] * q[node_edges[k]]
            div[j] = total
            p[j] = min(ps[node[j]] - total + u[j] * inverse_cc, costs[j])
            work[j] = p[j] + total - u[j] * inverse_cc
        for v in numba.prange(voxels):
            total = np.float32(0.0)
            for k in range(voxel_start[v], voxel_start[v + 1]):
                total += work[voxel_nodes[k]]
            ps[v] = total / count[v] + shift[v]
        error = 0.0
        for j in numba.prange(nodes):
            residual = div[j] - ps[node[j]] + p[j]
            u[j] -= cc * residual
            error += abs(residual)
        error /= max(nodes, 1)
    return error


# --- seeds and region of interest ---------------------------------------------------------------

def seed_voxels(ct: sitk.Image, seeds: dict, ct_array: np.ndarray | None = None) -> dict[int, np.ndarray]:
    """Voxel indices [z, y, x] of each label's seeds, after the checks of bad input: every label has
    seeds, lies in 1-255 (uint8 output), and every seed is inside the image, not in air, and not in a
    voxel another label also seeds."""
    if not seeds:
        raise InputError("seeds: no labels given")
    array = sitk.GetArrayViewFromImage(ct) if ct_array is None else ct_array
    points = {}
    for label, group in seeds.items():
        label = int(label)
        group = np.asarray(group, float).reshape(-1, 3) if np.size(group) else np.zeros((0, 3))
        if not 1 <= label <= 255:
            raise InputError(f"seed label {label}: must be a fragment number in 1-255")
        if len(group) == 0:
            raise InputError(f"label {label} has no seed points")
        points[label] = group
    io.check_points_in_image(points, ct)
    owner: dict[tuple, int] = {}
    voxels = {}
    for label, group in sorted(points.items()):
        index = np.rint(physical_to_continuous_index(ct, group)).astype(int)
        index = np.clip(index, 0, np.array(ct.GetSize()) - 1)
        kji = index[:, ::-1]
        for number, (point, voxel) in enumerate(zip(group, kji), start=1):
            value = float(array[tuple(voxel)])
            where = f"seed {number} of label {label} at LPS {np.round(point, 2).tolist()} mm"
            if value < AIR_HU:
                raise InputError(f"{where} is in air ({value:.0f} HU < {AIR_HU:.0f} HU)")
            other = owner.setdefault(tuple(voxel), label)
            if other != label:
                raise InputError(f"{where} falls in the voxel {voxel[::-1].tolist()} that label {other} "
                                 f"also seeds (one voxel, two labels)")
        voxels[label] = np.unique(kji, axis=0)
    return voxels


def region_of_interest(ct_array: np.ndarray, threshold_hu: float, seeds_kji: dict, spacing,
                       margin_mm: float = 6.0, reach_mm: float = 10.0) -> tuple:
    """Bounding box (slices [z, y, x]) of the bone-like pieces (``HU > threshold_hu``, 26-connected) that
    come within ``reach_mm`` of a seed, and of the seeds, widened by ``margin_mm``."""
    spacing_zyx = np.asarray(spacing, float)[::-1]
    candidate = sitk.GetImageFromArray((ct_array > threshold_hu).astype(np.uint8))
    components = sitk.GetArrayFromImage(sitk.ConnectedComponent(candidate, True))
    all_seeds = np.concatenate(list(seeds_kji.values()))
    reach = np.ceil(reach_mm / spacing_zyx).astype(int)
    chosen = set()
    for voxel in all_seeds:
        box = tuple(slice(max(v - r, 0), v + r + 1) for v, r in zip(voxel, reach))
        chosen.update(int(c) for c in np.unique(components[box]) if c)
    lower, upper = all_seeds.min(0), all_seeds.max(0)
    boxes = ndimage.find_objects(components)
    for c in chosen:
        box = boxes[c - 1]
        lower = np.minimum(lower, [s.start for s in box])
        upper = np.maximum(upper, [s.stop - 1 for s in box])
    pad = np.ceil(margin_mm / spacing_zyx).astype(int)
    lower = np.maximum(lower - pad, 0)
    upper = np.minimum(upper + pad + 1, ct_array.shape)
    return tuple(slice(int(a), int(b)) for a, b in zip(lower, upper))


def _face_neighbours(mask: np.ndarray) -> np.ndarray:
    return ndimage.binary_dilation(mask, ndimage.generate_binary_structure(3, 1))


# --- post-processing ----------------------------------------------------------------------------

def keep_seeded_components(labels: np.ndarray, seeds_kji: dict, detached: np.ndarray | None = None,
                           barred: dict | None = None) -> np.ndarray:
    """Each label keeps only its face-connected pieces that hold one of its seeds; an orphan piece goes to
    the label it shares most faces with, or to background if it touches none (in place, returned).
    ``barred``: {label: bool array of labels' shape}, where that label takes no orphan (one that lies
    mostly there): beyond the mid-sagittal plane for an innominate, where case_001's right pubic body,
    cut loose from its bone, went to the left innominate it was pressed on.
    ``detached``: if given (labels' shape), receives the label of each orphan that went to background."""
    faces = ndimage.generate_binary_structure(3, 1)
    barred = barred or {}
    for _ in range(3):  # an orphan can touch another orphan; three passes settle every real case
        changed = False
        for label, voxels in seeds_kji.items():
            box = bounding_box(labels == label, 1)
            if box is None:
                continue
            pieces, count = ndimage.label(labels[box] == label, faces)
            if count <= 1:
                continue
            local = voxels - [s.start for s in box]
            inside = np.all((local >= 0) & (local < pieces.shape), axis=1)
            seeded = set(pieces[tuple(local[inside].T)].tolist()) - {0}
            for piece in set(range(1, count + 1)) - seeded:
                orphan = pieces == piece
                values, shared = np.unique(labels[box][_face_neighbours(orphan) & ~orphan], return_counts=True)
                takers = {v: n for v, n in zip(values.tolist(), shared.tolist()) if v not in (0, label)
                          and not (v in barred and np.mean(barred[v][box][orphan]) > 0.5)}
                labels[box][orphan] = max(takers, key=takers.get) if takers else 0
                if detached is not None and not takers:
                    detached[box][orphan] = label
                changed = True
        if not changed:
            break
    return labels


def overruled_clicks(labels: np.ndarray, seeds_kji: dict, spacing, radius_mm: float = OVERRULED_RADIUS_MM,
                     share: float = OVERRULED_SHARE) -> list[dict]:
    """The clicks whose own label holds less than ``share`` of the labelled voxels within ``radius_mm``
    of them: another label took the bone around the click, which then keeps little more than the click
    itself (two fragments pressed together where the image shows no gap, clicked close on both sides).
    Returns ``[{"label", "voxel" (the click's [z, y, x]), "share", "taker" (the label that holds most
    there)}]``, in the order of ``seeds_kji``."""
    found = []
    for label, voxels in seeds_kji.items():
        for voxel in np.asarray(voxels).reshape(-1, 3):
            around = labels[tuple(_ball_around(voxel, radius_mm, spacing, labels.shape).T)]
            around = around[around > 0]
            own = float(np.mean(around == label)) if around.size else 1.0
            if own < share:
                others = around[around != label]
                found.append({"label": int(label), "voxel": voxel.tolist(), "share": own,
                              "taker": int(np.bincount(others).argmax())})
    return found


def grow_rim(labels: np.ndarray, bone_like: np.ndarray, spacing, reach_mm: float,
             prefer: np.ndarray | None = None, barred: dict | None = None) -> np.ndarray:
    """Each label takes the background voxels that are ``bone_like`` and reachable from it through such
    voxels in face steps within ``reach_mm`` (steps of the finest spacing), in place, returned.

    Where fragments of one bone (PENGWIN decade) both reach a voxel, the first to arrive takes it (a tie
    stays background); where labels of two bones reach it, it stays background, so a gap between two
    bones stays open, unless ``prefer`` (a decade per voxel, 0 for none) names one of them: that bone
    then takes it. With D1's bone (``reclaim_mm``): the thin plates and tips the regulariser shaved off;
    with the intensity model's bone before the partial-volume rule (``rim_mm``): the rim annotators count
    as bone. ``barred``: {label: bool array of labels' shape} where that label's bone contests nothing
    (far on the other innominate's side of the midline prior's plane): it takes a voxel there only if
    no other bone reaches it."""
    steps = max(1, int(round(reach_mm / min(spacing))))
    free = bone_like & (labels == 0)
    barred = barred or {}
    bones = _labels_by_decade(int(v) for v in np.unique(labels[labels > 0]))
    # per voxel: how many bones reach it, how many of them are not barred there, and their owners
    claimed, claimed_free = (np.zeros(labels.shape, labels.dtype) for _ in range(2))
    preferred = np.zeros(labels.shape, labels.dtype)  # the owner within the bone that ``prefer`` names
    reached_by, reached_free = (np.zeros(labels.shape, np.uint8) for _ in range(2))
    for decade, members in bones.items():
        own = np.isin(labels, members)
        box = bounding_box(own, steps + 1)
        owner, arrival = _first_arrival(np.where(own[box], labels[box], 0).astype(labels.dtype),
                                        np.ascontiguousarray(free[box]), steps)
        reached = arrival > 0
        reached_by[box] += reached
        claimed[box][reached] = owner[reached]
        bar = np.zeros(reached.shape, bool)
        for label in set(members) & set(barred):
            bar |= barred[label][box]
        unbarred = reached & ~bar
        reached_free[box] += unbarred
        claimed_free[box][unbarred] = owner[unbarred]
        if prefer is not None:
            named = reached & (prefer[box] == decade)
            preferred[box][named] = owner[named]
    take = (reached_by == 1) & (claimed > 0)
    labels[take] = claimed[take]
    unopposed = (reached_by > 1) & (reached_free == 1) & (claimed_free > 0)  # the others are barred there
    labels[unopposed] = claimed_free[unopposed]
    contested = (reached_by > 1) & (reached_free != 1) & (preferred > 0)
    labels[contested] = preferred[contested]
    return labels


@numba.njit(cache=True)
def _first_arrival(sources, free, steps):
    """Breadth-first fronts from every labelled voxel of ``sources`` through the ``free`` voxels in face
    steps, at most ``steps``: ``(owner, arrival)``, the label that reached each voxel first (0 for a tie
    between labels, and where none arrived) and its step (-1 where none arrived, 0 at the sources)."""
    nz, ny, nx = sources.shape
    label = sources.ravel()
    passable = free.ravel()
    owner = label.copy()
    arrival = np.full(label.size, -1, np.int32)
    queue = np.empty(label.size, np.int64)
    tail = 0
    for i in range(label.size):
        if label[i] > 0:
            arrival[i] = 0
            queue[tail] = i
            tail += 1
    plane = ny * nx
    for head in range(label.size):
        if head == tail:
            break
        i = queue[head]
        step = arrival[i]
        if step >= steps or owner[i] == 0:  # at the reach, or a tie, which carries no label on
            continue
        z, y, x = i // plane, (i // nx) % ny, i % nx
        for j, inside in ((i - plane, z > 0), (i + plane, z < nz - 1), (i - nx, y > 0),
                          (i + nx, y < ny - 1), (i - 1, x > 0), (i + 1, x < nx - 1)):
            if not inside or not passable[j] or label[j] > 0:
                continue
            if arrival[j] < 0:
                arrival[j] = step + 1
                owner[j] = owner[i]
                queue[tail] = j
                tail += 1
            elif arrival[j] == step + 1 and owner[j] != owner[i]:
                owner[j] = 0
    return owner.reshape(sources.shape), arrival.reshape(sources.shape)


def fill_cavities(labels: np.ndarray, values, spacing=None, closing_mm: float = 0.0,
                  orientations: int = CAVITY_ORIENTATIONS) -> np.ndarray:
    """Fill the background cavities each label encloses (marrow as dark as soft tissue), in place.

    A background voxel is a cavity of a label if the label encloses it within its slice in at least
    ``orientations`` of the three slice orientations (voxel axes) - see :func:`enclosed_in_slices`. With
    ``closing_mm``, the label is first closed by a ball of that radius, so that pits and channels narrower
    than that count as enclosed too (background voxels only are taken)."""
    radius = [0, 0, 0] if not closing_mm else \
        [max(1, int(round(closing_mm / h))) for h in np.asarray(spacing, float)[::-1]]
    if closing_mm:
        ball = np.ones([2 * r + 1 for r in radius], bool)
        grid = np.indices(ball.shape) - np.array(radius)[:, None, None, None]
        ball = np.sum((grid / np.maximum(np.array(radius), 1)[:, None, None, None]) ** 2, axis=0) <= 1.0

    def cavity(label):  # reads only the label's own voxels, which no other label's fill changes
        box = bounding_box(labels == label, np.array(radius) + 1)
        if box is None:
            return None, None
        mask = labels[box] == label
        if closing_mm:
            mask = ndimage.binary_closing(mask, ball) | mask
        return box, enclosed_in_slices(mask, orientations)

    # the labels' cavities at once, then filled in the labels' order (a voxel two labels enclose: the first)
    for label, (box, inside) in zip(values, concurrently([lambda label=label: cavity(label) for label in values])):
        if box is not None:
            region = labels[box]
            region[inside & (region == 0)] = label
    return labels


def enclosed_in_slices(mask: np.ndarray, orientations: int = CAVITY_ORIENTATIONS) -> np.ndarray:
    """The voxels off a 3D ``mask`` that it encloses within their 2D slice (no in-plane face-connected path
    off the mask reaches the slice's edge) in at least ``orientations`` (1-3) of the three orientations.

    A cavity closed in 3D is enclosed in every slice through it (3 of 3). Marrow that opens to the outside
    through a gap in the cortex is still enclosed in 2 or 3 orientations, except in line with the gap;
    a channel (the sacral canal, a foramen) or a cup's hollow (the acetabulum's, cut by a tangent slice) is
    enclosed only in the slices across it (1 of 3). Session 28: 2 of 3 took real CT 001's sacral marrow
    (Dice 0.812 -> 0.916) and left the simulated cases as they were; 1 of 3 also fills acetabula."""
    votes = np.zeros(mask.shape, np.uint8)
    in_plane = np.zeros((3, 3, 3), bool)
    in_plane[1, 1, :] = in_plane[1, :, 1] = True  # face neighbours within a slice of axis 0
    for axis in range(3):
        off = np.pad(~np.moveaxis(mask, axis, 0), ((0, 0), (1, 1), (1, 1)), constant_values=True)
        pieces, count = ndimage.label(off, in_plane)
        outside = np.zeros(count + 1, bool)
        outside[pieces[:, 0, 0]] = True  # each slice's padded frame is one piece, joined to its edge
        outside[0] = True  # the mask itself
        votes += np.moveaxis(~outside[pieces[:, 1:-1, 1:-1]], 0, axis)
    return votes >= orientations


def _enclosed(mask: np.ndarray) -> np.ndarray:
    """The voxels off ``mask`` that no face-connected path off it joins to the array's border: the holes
    that ``ndimage.binary_fill_holes`` fills, from one labelling pass instead of its repeated dilations."""
    pieces, _ = ndimage.label(np.pad(~mask, 1, constant_values=True))  # the padding joins the border's pieces
    return (pieces != pieces[0, 0, 0])[1:-1, 1:-1, 1:-1] & ~mask


# --- the CMF segmentation -----------------------------------------------------------------------

@dataclass(frozen=True)
class CMFParameters:
    """Options of ``segment(..., method="cmf")`` (lengths in mm)."""
    beta: float = 0.5                  # weight of the seed distance D2 (Eq. 1)
    gamma: float = 3.0                 # weight of the regulariser (Eq. 1)
    data_weight: float = 16.0          # per mm: region costs per mm^3 against gamma * g per mm^2
    gradient_sigma_mm: float = 1.0     # Gaussian of the CT gradients
    gradient_scale: float = 100.0      # s of Eq. (2), HU/mm: g = 1 + exp(-|grad I| / s)
    distance_gradient_scale: float = 15.0  # s_w, HU/mm: the geodesic's local cost exp(|grad I_w| / s_w)
    distance_scale_mm: float = 20.0    # L in D2 = 1 - exp(-T / L)
    distance_window_sd: float = 2.0    # I_w clipped at trabecular mean + this many trabecular SD
    bones_first: bool = True           # separate the bones (PENGWIN decades) first, then each bone's fragments
    bone_seed_release_mm: float = 3.0  # bones stage: a seed's front starts from the bone within this
    bone_competition: float = 0.5      # bones stage: a bone pays this x (1 - exp(-(T_n - T_min) / L))
    bone_fine_barriers: bool = True    # bones stage: a coarse voxel's geodesic cost is its dearest fine voxel's
    bone_valley_hu: float = 300.0      # bones stage: the geodesic also pays for valleys deeper than this (0: off)
    valley_scale_hu: float = 30.0      # ... exp((depth - bone_valley_hu) / this) more per mm (valley_depth)
    valley_cap: float = 8.0            # ... up to e^this, on top of the gradient's e^max_edge
    fragment_valleys: bool = True      # fragments stage: the geodesic pays for valleys deeper than bone_valley_hu too
    fragment_valley_solid_mm: float = 3.0  # ... where bone goes on this far past the valley (0: anywhere; valley_depth)
    bone_midline_mm: float = 5.0       # an innominate may cross the mid-sagittal plane this far free (0: off)
    midline_ramp_mm: float = 10.0      # ... then pays more over this many mm (midline_costs)
    contest_margin_mm: float = np.inf  # a fragment competes where its T is within this of the nearest's
    max_edge: float = 8.0              # cap of the geodesic's gradient exponent (local cost <= e^8 before valleys)
    partial_volume_occupancy: float | None = 0.5  # bone fraction a surface voxel needs (None: off)
    partial_volume_cortex_sd: float = 1.0  # ... beside cortex denser than cortical mean - this many SD
    reclaim_mm: float = 120.0          # labels then take the bone (by D1) they reach within this (0: off; grow_rim)
    reclaim_detached: bool = True      # ... where two bones reach it, the bone whose max-flow piece it was
    rim_mm: float = 0.0                # labels then take the bone-like rim within this, as annotators do (0: off)
    coarse_mm: float = 2.0             # voxel size of the coarse level (one level if the CT is coarser)
    bone_coarse_max: bool = False      # bones stage, coarse level: background pays a block's largest P(bone) (measured, off)
    fine_margin: float | None = None   # fine level: voxels whose best label wins by more are not solved
    fragment_band: int = 2             # fine level: fragments compete this many coarse voxels into bone
    fine_geodesic: bool = False        # D2 at the fine level from its own fast marching (else coarse T)
    fine_iterations: int = 60          # fine level: at most this many iterations (it starts close)
    roi_margin_mm: float = 6.0
    cc: float = 0.3                    # augmented Lagrangian step (Yuan et al.)
    max_iterations: int = 300
    tolerance: float = 1e-4
    fill_cavities: bool = True         # background a label encloses in >= cavity_orientations slice orientations
    cavity_orientations: int = CAVITY_ORIENTATIONS  # ... of the three (enclosed_in_slices)
    closing_mm: float = 0.0            # ... and pits narrower than this (0: enclosed cavities only)
    adapt_intensity: bool = True       # re-estimate the trabecular HU around the seeds (adapt_to_seeds)
    intensity_model: str | None = None  # path of another bone_intensity_model.json


def data_probability(ct: np.ndarray, model: IntensityModel, params: CMFParameters, table=None) -> np.ndarray:
    """P(bone) of every voxel as D1 uses it: the intensity model's, with the partial-volume rule at the
    bone surface (:func:`partial_volume_probability`, ``params.partial_volume_*``)."""
    cortical = model.cortical
    return partial_volume_probability(ct, bone_probability(ct, model, table), model.soft_tissue[1],
                                      params.partial_volume_occupancy,
                                      cortical[1] - params.partial_volume_cortex_sd * cortical[2])


def partial_volume_probability(ct: np.ndarray, probability: np.ndarray, tissue_hu: float,
                               occupancy: float | None, cortex_hu: float = 0.0) -> np.ndarray:
    """D1 at the bone surface: a voxel beside soft tissue and beside dense cortex (brighter than
    ``cortex_hu``) counts as bone only if its HU says it is at least ``occupancy`` bone between the tissue
    (``tissue_hu``) and the brightest voxel around it (3 x 3 x 3) - its centre then lies inside the bone,
    and the halo that blurring spreads around the cortex is not bone. Elsewhere ``probability`` is kept."""
    if not occupancy:
        return probability
    brightest = box_extreme(ct, (1, 1, 1), maximum=True)
    halo = (box_extreme(ct, (1, 1, 1), maximum=False) < tissue_hu + 50.0) & (brightest > cortex_hu)
    fraction = (ct - tissue_hu) / np.maximum(brightest - tissue_hu, 1.0)
    step = 1.0 / (1.0 + np.exp(-(np.clip(fraction, -1, 2) - occupancy) / 0.05))
    return np.where(halo, np.minimum(probability, step), probability).astype(np.float32)


def _block_mean(array: np.ndarray, factors) -> np.ndarray:
    """Mean (float32) over blocks of ``factors`` voxels (z, y, x); a block cut by the array's end is
    filled up with copies of the last voxel, as if the array were padded by its edge values."""
    return _block_reduce(np.ascontiguousarray(array), np.array(factors, np.int64), True).astype(np.float32)


def _block_max(array: np.ndarray, factors) -> np.ndarray:
    """Largest value of each block of ``factors`` voxels (z, y, x)."""
    return _block_reduce(np.ascontiguousarray(array), np.array(factors, np.int64), False).astype(array.dtype)


@numba.njit(cache=True, parallel=True)
def _block_reduce(array, factors, mean):
    """Block means (float64 sums) or maxima of :func:`_block_mean` / :func:`_block_max`."""
    nz, ny, nx = array.shape
    fz, fy, fx = factors[0], factors[1], factors[2]
    out = np.empty(((nz + fz - 1) // fz, (ny + fy - 1) // fy, (nx + fx - 1) // fx))
    for k in numba.prange(out.shape[0]):
        for j in range(out.shape[1]):
            for i in range(out.shape[2]):
                total, largest = 0.0, -np.inf
                for a in range(k * fz, k * fz + fz):
                    for b in range(j * fy, j * fy + fy):
                        for c in range(i * fx, i * fx + fx):
                            value = array[min(a, nz - 1), min(b, ny - 1), min(c, nx - 1)]
                            total += value
                            largest = max(largest, value)
                out[k, j, i] = total / (fz * fy * fx) if mean else largest
    return out


def _block_repeat(array: np.ndarray, factors, shape) -> np.ndarray:
    """Each coarse voxel copied to its block of fine voxels, cropped to ``shape`` (inverse of _block_mean)."""
    for axis, f in enumerate(factors):
        array = np.repeat(array, f, axis=axis)
    return array[:shape[0], :shape[1], :shape[2]]


def seed_distances(ct: np.ndarray, spacing, seeds_kji: dict, probability: np.ndarray, model: IntensityModel,
                   params: CMFParameters, stop: float = np.inf, release_mm: float | None = None,
                   fine: tuple | None = None, valley_hu: float = 0.0, fine_valleys: bool = False,
                   valley_solid_mm: float = 0.0) -> np.ndarray:
    """Geodesic arrival times T_n (mm-equivalent) from each label's seeds, [label, z, y, x].

    The front moves within the bone-like voxels (:func:`front_domain`; one-voxel holes closed where the
    CT is brighter than soft tissue's mean + 1 SD, so that no closing bridges a joint space) with
    local cost ``exp(|grad I_w| / s_w)``, ``I_w`` the CT clipped to [tissue mean, trabecular mean +
    ``distance_window_sd`` SD] HU of the intensity model: transitions between soft tissue and bone
    (gaps, fracture lines) and onto the dense ridge of a contact are dear, the cortex / trabecular
    transition inside a bone costs little. If a seed lies above that window (a click on dense cortex,
    which its front could not leave cheaply), the window stops at the trabecular mean instead - or, with
    ``release_mm``, the window stays and every seed's front also starts from the bone-like voxels under
    the window's top within ``release_mm`` of it: a click on dense cortex, and a click on the steep edge
    between cortex and marrow, whose front could not leave the edge cheaply either (real CT 001's one
    click on its right innominate, 345 HU, reached one voxel within T < 80 mm at 1 mm, and the sacrum
    took the bone). ``fine`` = (CT, spacing, block factors): the CT of which
    ``ct`` is the block mean; each block's local cost is then its dearest fine voxel's, so that a gap or a
    dense ridge thinner than a block stays a barrier - or, with ``fine_valleys``, only the valley term is
    the block's largest fine one, the gradient term the block mean's. ``valley_hu`` > 0: the local cost is
    also multiplied by ``exp((d - valley_hu) / valley_scale_hu)``, at most ``exp(valley_cap)``, where the
    :func:`valley_depth` d (of the CT up to the cortical mean + 2 SD; with bone going on ``valley_solid_mm``
    past it, if > 0) exceeds ``valley_hu``: the thin darker sheet where two cortices press together, which
    the window's top hides.
    ``inf`` where the front does not reach (or beyond ``stop``)."""
    low = model.soft_tissue[1]
    _, cortical_mean, cortical_sd = model.cortical
    valley = (cortical_mean + 2.0 * cortical_sd, valley_hu, valley_solid_mm) if valley_hu > 0 else None
    high = model.trabecular[1] + params.distance_window_sd * model.trabecular[2]
    starts = dict(seeds_kji)
    bone_like = front_domain(probability, model)
    if release_mm is None:
        if any(np.any(ct[tuple(v.T)] > high) for v in seeds_kji.values()):
            high = model.trabecular[1]  # a seed on the dense ridge could not leave it: the plain window
    else:  # every click is a spot on the bone: its front starts from the bone under the window's top there
        for label, voxels in seeds_kji.items():
            ball = _ball_around(voxels, release_mm, spacing, ct.shape)
            ball = ball[(ct[tuple(ball.T)] <= high) & bone_like[tuple(ball.T)]]
            starts[label] = np.unique(np.concatenate([voxels, ball]), axis=0)
    if fine is None:
        exponent = _cost_exponent(ct, spacing, low, high, params, valley)
    else:
        fine_ct, fine_spacing, factors = fine
        if not fine_valleys:
            exponent = _block_max(_cost_exponent(fine_ct, fine_spacing, low, high, params, valley), factors)
        else:  # block maxima of the gradient term too would make every block of a thin plate dear
            exponent = _cost_exponent(ct, spacing, low, high, params)
            if valley is not None:
                exponent += _block_max(_valley_excess(fine_ct, fine_spacing, low, valley, params), factors)
    # one-voxel holes closed, but never across soft tissue: the closing bridged real CT 001's sacroiliac
    # joint space (1-2 coarse voxels between fatty bone), and the sacrum's front took the ilium (session 29)
    domain = ndimage.binary_closing(bone_like, np.ones((3, 3, 3), bool), border_value=0)
    domain &= ct > tissue_top_hu(model)
    domain |= bone_like
    for voxels in seeds_kji.values():
        domain[tuple(voxels.T)] = True
    speed = np.where(domain, np.exp(-exponent), 0).astype(np.float32)
    return np.stack([geodesic_distance(speed, spacing, voxels, stop) for voxels in starts.values()])


def tissue_top_hu(model: IntensityModel) -> float:
    """Soft tissue's mean + 1 SD (HU): the fronts' domain stays above it (:func:`front_domain`, and the
    closing of :func:`seed_distances`)."""
    _, mean, sd = model.soft_tissue
    return mean + sd


def front_domain(probability: np.ndarray, model: IntensityModel) -> np.ndarray:
    """Where the geodesic fronts may move: P(bone) >= 0.1, and above what the model gives soft tissue one
    SD above its mean (:func:`tissue_top_hu`). A wide trabecular component (adapted to fatty marrow around
    the clicks) lifts soft tissue's P(bone) above 0.1: real CT 001's 0-100 HU have 0.175, and the sacrum's
    front ran through the soft tissue into the right ilium, whose own front, from one click, arrived later
    (session 28)."""
    tissue = float(bone_probability(np.array([tissue_top_hu(model)], np.float32), model)[0])
    return (probability >= 0.1) & (probability > tissue)


def _cost_exponent(ct: np.ndarray, spacing, low: float, high: float, params: CMFParameters,
                   valley: tuple | None = None) -> np.ndarray:
    """|grad I_w| / s_w of the geodesic's local cost exp(.), I_w = ``ct`` clipped to [low, high], capped at
    ``max_edge``; with ``valley`` (see :func:`_valley_excess`) also + its valley excess, capped on its own:
    under one shared cap a valley cost nothing more where an edge already took the gradient term to the cap
    (every block of a thin plate, under the bones stage's fine barriers; session 31)."""
    gradient = gradient_magnitude(np.clip(ct, low, high), spacing, max(params.gradient_sigma_mm, 0.5 * max(spacing)))
    exponent = np.minimum(gradient / np.float32(params.distance_gradient_scale), np.float32(params.max_edge))
    if valley is not None:
        exponent += _valley_excess(ct, spacing, low, valley, params)
    return exponent


def _valley_excess(ct: np.ndarray, spacing, low: float, valley: tuple, params: CMFParameters) -> np.ndarray:
    """(d - threshold) / ``valley_scale_hu``, at most ``valley_cap``, where the :func:`valley_depth` d of
    ``ct`` clipped to [low, top] (counted where bone goes on ``solid_mm`` past the valley, if > 0) exceeds
    the threshold, else 0 (``valley`` = (top HU, threshold HU, solid_mm))."""
    top, threshold, solid_mm = valley
    depth = valley_depth(ct, spacing, low, top, solid_mm)
    excess = np.maximum(depth - np.float32(threshold), 0) / np.float32(params.valley_scale_hu)
    return np.minimum(excess, np.float32(params.valley_cap))


def valley_depth(ct: np.ndarray, spacing, low: float, high: float, solid_mm: float = 0.0) -> np.ndarray:
    """How far (HU) each voxel of ``ct`` (clipped to [low, high]) lies below its surroundings within about
    1 mm: the grey closing minus the image (black top-hat, a box of 2 round(1 mm / h) + 1 voxels per axis).
    High in a sheet thinner than the box and darker than both its sides - a joint space, or the
    partial-volume valley where two cortices press together (about 600 HU between cortices of 1300 in the
    simulator's contacts) - and near 0 inside trabecular bone (its 99th percentile ~330 HU there) and
    along a plain edge.

    ``solid_mm`` > 0: the depth along each axis alone (a closing by a segment), counted only where the
    voxels within ``solid_mm`` along that axis are all bone (more than ``low`` + 150 HU): the sheet between
    two pressed fragments has bone on both sides, the marrow of a thin plate, darker than the plate's two
    cortices across it, soft tissue just past them."""
    clipped = np.clip(ct, low, high).astype(np.float32)
    radius = [max(1, int(round(1.0 / h))) for h in np.asarray(spacing, float)[::-1]]

    def closing(radius_zyx):  # grey closing by the box of these radii (0: that axis left out)
        return box_extreme(box_extreme(clipped, radius_zyx, maximum=True), radius_zyx, maximum=False)

    if solid_mm <= 0:
        return closing(radius) - clipped
    bone = (clipped > np.float32(low + 150.0)).astype(np.float32)
    depth = np.zeros_like(clipped)
    for axis, h in enumerate(np.asarray(spacing, float)[::-1]):
        along, reach = [0, 0, 0], [0, 0, 0]
        along[axis], reach[axis] = radius[axis], max(1, int(round(solid_mm / h)))
        solid = box_extreme(bone, reach, maximum=False) > 0
        depth = np.maximum(depth, np.where(solid, closing(along) - clipped, 0))
    return depth


def box_extreme(array: np.ndarray, radius_zyx, maximum: bool) -> np.ndarray:
    """The largest (``maximum``) or smallest value of ``array`` [z, y, x] in the box of 2 r + 1 voxels per
    axis around each voxel (``radius_zyx`` r), the box cut at the array's border: ``ndimage.maximum_filter``
    / ``minimum_filter`` of that size (their default border mode, reflect, only repeats values inside
    the box), as one compiled 1D pass per axis shared out among the cores."""
    result = np.ascontiguousarray(array)
    for axis, r in enumerate(radius_zyx):
        if r > 0:
            result = _axis_extreme(result, axis, int(r), bool(maximum))
    return result.copy() if result is array else result


@numba.njit(cache=True, parallel=True, fastmath=True)
def _axis_extreme(array, axis, radius, maximum):
    """Extreme of each window of 2 ``radius`` + 1 voxels along ``axis`` of a C-contiguous 3D ``array``:
    the window's voxels are folded in one offset at a time, each fold a pass along x (contiguous)."""
    nk, nj, ni = array.shape
    out = array.copy()  # offset 0 folded in
    for k in numba.prange(nk):
        for offset in range(-radius, radius + 1):
            if offset == 0:
                continue
            if axis == 0 and 0 <= k + offset < nk:
                for j in range(nj):
                    _fold(out[k, j], array[k + offset, j], maximum)
            elif axis == 1:
                for j in range(max(0, -offset), min(nj, nj - offset)):
                    _fold(out[k, j], array[k, j + offset], maximum)
            elif axis == 2 and abs(offset) < ni:
                lo, hi = max(0, -offset), ni - max(0, offset)  # x where x + offset is inside
                for j in range(nj):
                    _fold(out[k, j, lo:hi], array[k, j, lo + offset:hi + offset], maximum)
    return out


@numba.njit(cache=True, fastmath=True, inline="always")
def _fold(target, values, maximum):
    """target = max(target, values) (or min), elementwise, in place."""
    for i in range(target.shape[0]):
        target[i] = max(target[i], values[i]) if maximum else min(target[i], values[i])


def midline_costs(labels: np.ndarray, spacing, left, right, margin_mm: float, ramp_mm: float,
                  weight: float, trim_mm: float = 25.0) -> dict:
    """Costs that keep the labels of two mirror bones (the innominates) on their sides of the mid-sagittal
    plane: ``{label: [z, y, x] costs}`` for each label in ``left`` and in ``right`` (collections of label
    values), or ``{}`` if ``labels`` holds none of one side.

    The plane is the bisector of the two sides' centroids in ``labels`` (a labelling on a grid of
    ``spacing`` (x, y, z) mm; for mirror-image bones the line between the centroids is the plane's
    normal), estimated again from the voxels more than ``trim_mm`` from it on their own side until it
    settles: a swap across the symphysis - the other innominate's front reaching a pubic ramus through
    the contact patch first - tilts the plain bisector by up to 4 deg and shifts it by 4.5 mm, three
    trimmed estimates by 0.4 deg and 0.4 mm (the benchmark's 30 cases). A label pays nothing up to
    ``margin_mm`` beyond the plane on the other side, then up to ``weight`` over ``ramp_mm`` more.
    Swapped pubic bone lies up to 45 mm past the plane; a hemipelvis pushed inwards crosses it by up to
    19 mm in the benchmark."""
    spacing = np.asarray(spacing, float)
    sides = [np.argwhere(np.isin(labels, list(side))) * spacing[::-1] for side in (left, right)]
    kept, normal, offset = sides, None, None
    for _ in range(10):  # each estimate about halves the last one's error
        if not len(kept[0]) or not len(kept[1]):
            return {}
        centroids = [points.mean(axis=0) for points in kept]
        if np.allclose(centroids[0], centroids[1]):
            return {}
        last = (normal, offset)
        normal = (centroids[0] - centroids[1]) / np.linalg.norm(centroids[0] - centroids[1])
        offset = normal @ (centroids[0] + centroids[1]) / 2
        if last[0] is not None and abs(offset - last[1]) < 0.05 and normal @ last[0] > np.cos(np.radians(0.05)):
            break
        kept = [sides[0][sides[0] @ normal - offset > trim_mm], sides[1][sides[1] @ normal - offset < -trim_mm]]
    grid = np.ogrid[tuple(slice(0, n) for n in labels.shape)]
    towards_left = sum((g * (h * c)).astype(np.float32) for g, h, c in zip(grid, spacing[::-1], normal))
    towards_left = towards_left - np.float32(offset)  # mm from the plane
    ramp = np.float32(weight / ramp_mm)
    left_cost = np.clip((-towards_left - np.float32(margin_mm)) * ramp, 0, weight).astype(np.float32)
    right_cost = np.clip((towards_left - np.float32(margin_mm)) * ramp, 0, weight).astype(np.float32)
    return {**{label: left_cost for label in left}, **{label: right_cost for label in right}}


def seed_costs(arrival: np.ndarray, params: CMFParameters, competition: float = 0.0) -> np.ndarray:
    """beta * D2n = beta * (1 - exp(-T_n / L)): ~0 near the seeds, beta far from them or unreachable.

    With ``competition`` w > 0, each label also pays w * (1 - exp(-(T_n - T_min) / L)) for arriving
    later than the nearest label: far from every seed D2 saturates for all labels, and the regulariser
    alone would then choose, shrinking a label whose bone is large around its seeds to a ball."""
    scale = np.float32(params.distance_scale_mm)
    costs = params.beta * (1.0 - np.exp(-arrival / scale))
    if competition > 0:
        with np.errstate(invalid="ignore"):
            gap = np.where(np.isfinite(arrival), arrival - np.min(arrival, axis=0), np.inf)
        costs += competition * (1.0 - np.exp(-gap / scale))
    return costs.astype(np.float32)


def solve_band(free: np.ndarray, fixed: np.ndarray, candidates, costs, g: np.ndarray, spacing,
               params: CMFParameters) -> tuple[np.ndarray, dict]:
    """Continuous max-flow over the ``free`` voxels; label indices [z, y, x] (0 = background).

    ``fixed``: the labelling elsewhere (and the start); ``candidates(flat)`` and ``costs(flat)`` give
    [label index, voxel] booleans / costs at flat voxel indices. Each label is solved where it is a
    candidate; its neighbours outside (fixed voxels, or free ones where it is no candidate) enter through
    the regulariser as known values (:func:`band_graph`)."""
    shape = fixed.shape
    band_flat = np.flatnonzero(free)
    if len(band_flat) == 0:
        return fixed.copy(), {"free_voxels": 0, "label_nodes": 0, "iterations": 0, "residual": 0.0}
    band_candidates = candidates(band_flat)
    graph = band_graph(band_flat, list(band_candidates), shape, spacing, known=fixed)
    alpha = (params.gamma / params.data_weight * g.ravel()[band_flat[graph.node]]).astype(np.float32)
    node_costs = costs(band_flat)[graph.label_index, graph.node] + alpha * graph.boundary
    u0 = (fixed.ravel()[band_flat[graph.node]] == graph.label_index).astype(np.float32)
    u, info = continuous_max_flow(graph, node_costs, alpha, u0, params.cc, params.max_iterations,
                                  params.tolerance)
    membership = np.full((len(band_flat), len(band_candidates)), -np.inf, np.float32)
    membership[graph.node, graph.label_index] = u
    result = fixed.ravel().copy()
    result[band_flat] = np.argmax(membership, axis=1)
    info.update(free_voxels=int(len(band_flat)), label_nodes=int(len(graph.node)))
    return result.reshape(shape), info


def cmf_segment_array(ct: np.ndarray, spacing, seeds_kji: dict, model: IntensityModel,
                      params: CMFParameters = CMFParameters(), timer: StageTimer | None = None,
                      probability: np.ndarray | None = None, detached: np.ndarray | None = None) -> tuple:
    """Label array of ``ct`` ([z, y, x] HU, spacing (x, y, z) mm) from seed voxels ``{label: (k, 3)}``:
    ``(labels uint8, info)``. ``probability``: :func:`data_probability` of ``ct``, if the caller has it.
    ``detached``: if given (``ct``'s shape), receives the decade of each piece that the max-flow gave a
    bone but that came loose from the bone's seeds and went to background (:func:`keep_seeded_components`).

    With ``bones_first`` (and fragments of more than one bone, one of them broken) in two stages, as the
    geodesic's window must differ between them: first the bones, each seeded with all its fragments'
    seeds (PENGWIN labels: 1-10, 11-20, 21-30 are one bone each), under the wide window, so that the
    dense ridge where two bones press together (a sacroiliac joint, the symphysis) is a barrier, each
    seed starting its front from the bone within ``bone_seed_release_mm``; then each broken
    bone's fragments inside that bone alone (the CT outside it set to soft tissue), under the window that
    stops at the trabecular mean (``distance_window_sd`` = 0), where a contact between fragments of one
    bone must not trap a front; there, with ``fragment_valleys``, the front pays for the thin darker sheet
    where two fragments' cortices press together (``bone_valley_hu``) and bone goes on past it
    (``fragment_valley_solid_mm``), each coarse block for its deepest fine voxel's. Otherwise all labels
    at once (:func:`cmf_solve`)."""
    timer = timer or StageTimer()
    bones = _labels_by_decade(seeds_kji)
    if not params.bones_first or len(bones) < 2 or len(bones) == len(seeds_kji):
        result = cmf_solve(ct, spacing, seeds_kji, model, params, timer, probability=probability,
                           prior=_midline_prior(params, bones), detached=detached)
        if detached is not None:  # the pieces' fragment labels as their bones' decades
            detached[:] = np.array([0] + [_decade(v) for v in range(1, 256)], np.uint8)[detached]
        return result
    bone_seeds = {bone: np.concatenate([seeds_kji[label] for label in labels]) for bone, labels in bones.items()}
    # the stages' seconds add up over the bones and the fragments solves
    prior = _midline_prior(params, {bone: [bone] for bone in bones})
    bone_map, info = cmf_solve(ct, spacing, bone_seeds, model, params, timer, params.bone_seed_release_mm,
                               params.bone_competition, params.bone_fine_barriers, probability,
                               params.bone_valley_hu, prior, detached)
    info = {"bones_" + k: v for k, v in info.items()}
    result = np.zeros(ct.shape, np.uint8)
    tissue = np.float32(model.soft_tissue[1])
    flat_window = dataclasses.replace(params, distance_window_sd=0.0, bone_coarse_max=False)
    valleys = dict(valley_hu=params.bone_valley_hu, fine_valleys=True,
                   valley_solid_mm=params.fragment_valley_solid_mm) if params.fragment_valleys else {}
    for bone, labels in bones.items():
        mask = bone_map == bone
        if len(labels) == 1:
            result[mask] = labels[0]
            continue
        seeded = mask.copy()  # the box holds the seeds too: one outside the bone then comes out empty
        seeded[tuple(bone_seeds[bone].T)] = True
        box = bounding_box(seeded, 3)
        start = np.array([b.start for b in box])
        inside = mask[box]
        fragments, fragment_info = cmf_solve(np.where(inside, ct[box], tissue), spacing,
                                             {label: seeds_kji[label] - start for label in labels}, model,
                                             flat_window, timer, **valleys)
        result[box][inside] = fragments[inside]
        info.update({f"bone_{bone}_" + k: v for k, v in fragment_info.items()})
    return result, info


def _midline_prior(params: CMFParameters, labels_by_decade: dict, margin_mm: float | None = None):
    """:func:`midline_costs` for ``cmf_solve``'s ``prior`` between the labels of the two innominates
    (``labels_by_decade``: {decade: the solve's labels of that bone}), free up to ``margin_mm`` (default
    ``bone_midline_mm``); None if it is off or an innominate has no label."""
    left, right = labels_by_decade.get(LEFT_DECADE, ()), labels_by_decade.get(RIGHT_DECADE, ())
    if params.bone_midline_mm <= 0 or not left or not right:
        return None
    # the most that the bones stage's geodesic terms can cost, so that crossing far loses to them
    margin_mm = params.bone_midline_mm if margin_mm is None else margin_mm
    return functools.partial(midline_costs, left=list(left), right=list(right), margin_mm=margin_mm,
                             ramp_mm=params.midline_ramp_mm, weight=params.beta + params.bone_competition)


def cmf_solve(ct: np.ndarray, spacing, seeds_kji: dict, model: IntensityModel, params: CMFParameters,
              timer: StageTimer | None = None, release_mm: float | None = None, competition: float = 0.0,
              fine_barriers: bool = False, probability: np.ndarray | None = None,
              valley_hu: float = 0.0, prior=None, detached: np.ndarray | None = None,
              fine_valleys: bool = False, valley_solid_mm: float = 0.0) -> tuple:
    """One N-label CMF solve of all ``seeds_kji`` labels at once (``release_mm``: see
    :func:`seed_distances`; ``competition``: see :func:`seed_costs`; ``fine_barriers``: the coarse
    geodesic takes each block's dearest fine local cost, see ``fine`` in :func:`seed_distances`;
    ``probability``: :func:`data_probability` of ``ct``, if the caller has it; ``valley_hu`` and
    ``valley_solid_mm``: see :func:`seed_distances`; ``fine_valleys``: each coarse block pays for its
    deepest fine valley (see ``fine_valleys`` in :func:`seed_distances`); ``prior(labels, spacing) ->
    {label: costs}``: costs that labels pay on top, given the pointwise labelling, e.g.
    :func:`midline_costs` - where they pay, they take no orphan piece either (``barred`` of
    :func:`keep_seeded_components`); ``detached``: see :func:`keep_seeded_components`).

    Coarse to fine. On a grid of about ``coarse_mm`` the geodesic distances are computed and the
    N-label problem is solved wherever labels compete: every fragment whose T is within
    ``contest_margin_mm`` of the nearest one, background next to the pointwise bone surface. At the
    CT's resolution it is solved again within one coarse voxel of the coarse boundaries, at the voxels
    whose best label does not win by ``fine_margin`` (the others take it), with the full-resolution D1
    and g. Returns ``(labels uint8, info)``."""
    timer = timer or StageTimer()
    spacing = np.asarray(spacing, float)
    values = np.array([0] + list(seeds_kji), np.uint8)
    factors = [max(1, int(round(params.coarse_mm / h))) for h in spacing[::-1]]
    two_levels = max(factors) > 1
    table = bone_probability_table(model)
    hard = hard_seeds(ct, seeds_kji, model)
    with timer.stage("features"):
        if probability is None:
            probability = data_probability(ct, model, params, table)
        g = edge_weight(gradient_magnitude(ct, spacing, params.gradient_sigma_mm), params.gradient_scale)
        if two_levels:
            coarse_spacing = spacing * np.array(factors[::-1])
            coarse_ct, coarse_probability, coarse_g = (_block_mean(a, factors) for a in (ct, probability, g))
            coarse_seeds = {k: np.unique(v // factors, axis=0) for k, v in seeds_kji.items()}
            coarse_hard = {k: np.unique(v // factors, axis=0).reshape(-1, 3) for k, v in hard.items()}
        else:
            coarse_spacing, coarse_ct, coarse_probability, coarse_g, coarse_seeds, coarse_hard = \
                spacing, ct, probability, g, seeds_kji, hard
    with timer.stage("geodesic"):
        # at the coarse level for the competition over the whole bone; at the CT's resolution, where
        # thin gaps show, up to where D2 has saturated, for the costs
        arrival = seed_distances(coarse_ct, coarse_spacing, coarse_seeds, coarse_probability, model, params,
                                 release_mm=release_mm,
                                 fine=(ct, spacing, factors) if two_levels and (fine_barriers or fine_valleys)
                                 else None, valley_hu=valley_hu, fine_valleys=fine_valleys and not fine_barriers,
                                 valley_solid_mm=valley_solid_mm)
        if two_levels and params.fine_geodesic:
            fine_costs = seed_costs(seed_distances(ct, spacing, seeds_kji, probability, model, params,
                                                   stop=4.0 * params.distance_scale_mm, release_mm=release_mm),
                                    params, competition)
            distance_costs = np.stack([_block_mean(c, factors) for c in fine_costs])
        elif two_levels:
            distance_costs = seed_costs(arrival, params, competition)
            fine_costs = None  # the coarse costs, looked up per fine voxel
        else:
            fine_costs = distance_costs = seed_costs(arrival, params, competition)
    with timer.stage("coarse max-flow" if two_levels else "max-flow"):
        background = _block_max(probability, factors) if two_levels and params.bone_coarse_max \
            else coarse_probability
        costs = np.concatenate([background[None], distance_costs])
        _hard_seeds(costs, coarse_hard)
        # start from the pointwise labelling, ties (far from every seed) going to the nearest seed
        nearest = np.where(np.isfinite(arrival), arrival, 1e30)
        tie_break = np.concatenate([np.zeros_like(costs[:1]), 1e-3 * nearest / (nearest + 1e3)])
        initial = np.argmin(costs + tie_break, axis=0).astype(np.uint8)
        barred = {}
        if prior is not None:
            for label, extra in prior(values[initial], coarse_spacing).items():
                i = int(np.flatnonzero(values == label)[0])
                costs[i] += extra
                barred[label] = _block_repeat(extra > 0, factors, ct.shape)
                if two_levels and fine_costs is None:  # the fine level looks the coarse costs up
                    distance_costs[i - 1] += extra
                elif two_levels:
                    fine_costs[i - 1] += _block_repeat(extra, factors, ct.shape)
            # the start stays the labelling without the prior: started from the labelling with it, the
            # solve stopped sooner and nearer that start (case_023's swap came back; session 21)
            _hard_seeds(costs, coarse_hard)
        box = np.ones((3, 3, 3), bool)
        candidates = np.empty(costs.shape, bool)
        candidates[0] = ndimage.binary_dilation(initial == 0, box)
        near_bone = ndimage.binary_dilation(initial > 0, box)
        candidates[1:] = (np.isfinite(arrival) & near_bone
                          & (arrival <= np.min(arrival, axis=0) + params.contest_margin_mm))
        _seed_candidates(candidates, coarse_hard)
        flat_costs, flat_candidates = costs.reshape(len(values), -1), candidates.reshape(len(values), -1)
        coarse, info = solve_band(candidates.sum(0) >= 2, initial, lambda f: flat_candidates[:, f],
                                  lambda f: flat_costs[:, f], coarse_g, coarse_spacing, params)
        if two_levels:
            info = {"coarse_" + k: v for k, v in info.items()}
    if two_levels:
        with timer.stage("fine max-flow"):
            fine, fine_info = _refine(ct.shape, factors, coarse, fine_costs if fine_costs is not None
                                      else distance_costs, probability, g, hard, spacing, params,
                                      coarse_costs=fine_costs is None)
            info.update(fine_info)
    else:
        fine = coarse
    with timer.stage("labels"):
        result = values[fine]
        keep_seeded_components(result, seeds_kji, detached, barred)
    return result, info


def _refine(shape, factors, coarse: np.ndarray, distance_costs: np.ndarray, probability: np.ndarray,
            g: np.ndarray, seeds_kji: dict, spacing, params: CMFParameters,
            coarse_costs: bool = False) -> tuple[np.ndarray, dict]:
    """The fine level of :func:`cmf_segment_array`: labels at the CT's resolution.

    Candidates: each label within one coarse voxel of where the coarse level put it, a fragment also
    within ``fragment_band`` coarse voxels inside the coarse bone (a fracture line is placed to within a
    few mm on the coarse grid, the bone surface to within one voxel), and background wherever the CT
    looks like soft tissue (P(bone) < 0.5: thin gaps the coarse grid could not see)."""
    count = len(distance_costs) + 1
    box = np.ones((3, 3, 3), bool)
    coarse_candidates = np.stack([ndimage.binary_dilation(coarse == i, box) for i in range(count)])
    inside = coarse > 0
    for i in range(1, count):
        wide = ndimage.binary_dilation(coarse == i, box, iterations=params.fragment_band)
        coarse_candidates[i] |= wide & inside
    contested = _block_repeat(coarse_candidates.sum(0) >= 2, factors, shape)
    # soft tissue that the coarse grid blurred into bone (a thin gap between fragments) may be background
    tissue_like = probability < 0.5
    contested |= tissue_like & (_block_repeat(coarse, factors, shape) > 0)
    coarse_shape = coarse.shape

    def to_coarse(flat):
        kji = np.unravel_index(flat, shape)
        return np.ravel_multi_index(tuple(k // f for k, f in zip(kji, factors)), coarse_shape)

    flat_candidates = coarse_candidates.reshape(count, -1)
    flat_distance = distance_costs.reshape(count - 1, -1)
    seed_flat = {i: np.ravel_multi_index(tuple(v.T), shape) for i, v in enumerate(seeds_kji.values(), start=1)
                 if len(v)}

    def candidates(flat):
        result = flat_candidates[:, to_coarse(flat)]
        result[0] |= tissue_like.ravel()[flat]
        return result

    def costs(flat):
        result = np.empty((count, len(flat)), np.float32)
        result[0] = probability.ravel()[flat]
        result[1:] = flat_distance[:, to_coarse(flat) if coarse_costs else flat]
        for i, where in seed_flat.items():  # seeds are hard constraints
            hit = np.isin(flat, where)
            result[:, hit] = BIG_COST
            result[i, hit] = 0.0
        return result

    fixed = _block_repeat(coarse, factors, shape)
    free = np.zeros(shape, bool)
    flat = np.flatnonzero(contested)
    if params.fine_margin is None:
        free.ravel()[flat] = True
    else:  # voxels whose best candidate wins clearly take it; the others are solved
        local = np.where(candidates(flat), costs(flat), np.inf)
        ordered = np.sort(local, axis=0)
        clear = ordered[1] - ordered[0] > params.fine_margin
        fixed.ravel()[flat[clear]] = np.argmin(local, axis=0).astype(fixed.dtype)[clear]
        free.ravel()[flat[~clear]] = True
    fine_params = dataclasses.replace(params, max_iterations=params.fine_iterations)
    return solve_band(free, fixed, candidates, costs, g, spacing, fine_params)


def hard_seeds(ct: np.ndarray, seeds_kji: dict, model: IntensityModel) -> dict:
    """The seed voxels that are hard constraints: those denser than soft tissue (mean + 2 SD of the main
    tissue component of the model). A click in soft tissue only starts a front, so a label seeded
    nowhere in bone comes out empty instead of as a speck."""
    _, mean, sd = model.soft_tissue
    return {label: voxels[ct[tuple(voxels.T)] >= mean + 2.0 * sd] for label, voxels in seeds_kji.items()}


def _hard_seeds(costs: np.ndarray, seeds_kji: dict) -> None:
    for i, voxels in enumerate(seeds_kji.values(), start=1):
        if len(voxels) == 0:
            continue
        where = tuple(voxels.T)
        costs[:, where[0], where[1], where[2]] = BIG_COST
        costs[i][where] = 0.0


def _seed_candidates(candidates: np.ndarray, seeds_kji: dict) -> None:
    for i, voxels in enumerate(seeds_kji.values(), start=1):
        if len(voxels) == 0:
            continue
        candidates[:, voxels[:, 0], voxels[:, 1], voxels[:, 2]] = False
        candidates[i][tuple(voxels.T)] = True


# --- the region-grow baseline (Fornaro et al. 2010) ---------------------------------------------

@dataclass(frozen=True)
class RegionGrowParameters:
    """Options of ``segment(..., method="region-grow")`` (lengths in mm)."""
    seed_radius_mm: float = 3.0        # the trabecular threshold is learned in balls around the seeds
    seed_sd: float = 2.5               # ... at mean - seed_sd * SD of the HU there
    tissue_sd: float = 2.5             # ... but never below soft tissue mean + this many SD (model)
    gamma: float = 3.0                 # weight of the cut against the distance term
    data_weight: float = 16.0          # per mm, as for CMF
    distance_scale_mm: float = 30.0    # distance-to-seed term T / (T + scale), T in bone (mm)
    coarse_mm: float = 2.0             # the fragments are separated on this grid
    one_seed: bool = True              # the study's protocol: the cut from each label's first seed (else all)
    roi_margin_mm: float = 6.0
    cc: float = 0.3
    max_iterations: int = 300
    tolerance: float = 1e-4
    intensity_model: str | None = None


def otsu_threshold(values: np.ndarray, bins: int = 256) -> float:
    """Otsu's threshold of a 1D sample (maximises the between-class variance)."""
    counts, edges = np.histogram(values, bins=bins)
    centers = 0.5 * (edges[1:] + edges[:-1])
    weight = np.cumsum(counts).astype(float)
    total = weight[-1]
    mean = np.cumsum(counts * centers)
    between = (mean[-1] * weight / total - mean) ** 2 / np.maximum(weight * (total - weight), 1e-12)
    return float(centers[np.argmax(between)])


def region_grow_array(ct: np.ndarray, spacing, seeds_kji: dict, model: IntensityModel,
                      params: RegionGrowParameters = RegionGrowParameters(),
                      timer: StageTimer | None = None) -> tuple:
    """The multi-step baseline on a ROI array: (1) cortical bone by Otsu's threshold of the body's HU,
    (2) trabecular bone grown from the cortex and the seeds through voxels above a threshold learned
    around the seeds, cavities filled, (3) fragments separated by a multi-label min-cut on the bone from
    the first seed of each label, or all its seeds without ``one_seed`` (edge weights from the CT gradient,
    a weak distance-to-seed term). Returns ``(labels uint8, info)``."""
    timer = timer or StageTimer()
    spacing = np.asarray(spacing, float)
    values = np.array([0] + list(seeds_kji), np.uint8)
    faces = ndimage.generate_binary_structure(3, 1)
    with timer.stage("threshold"):
        body = ct[ct > -200]
        cortical_hu = otsu_threshold(body[body < 2000])
        cortical = ct > cortical_hu
        radius = np.ceil(params.seed_radius_mm / spacing[::-1]).astype(int)
        around = []
        for voxels in seeds_kji.values():
            for v in voxels:
                box = tuple(slice(max(c - r, 0), c + r + 1) for c, r in zip(v, radius))
                around.append(ct[box].ravel())
        around = np.concatenate(around)
        _, tissue_mean, tissue_sd = model.soft_tissue
        trabecular_hu = max(tissue_mean + params.tissue_sd * tissue_sd,
                            float(around.mean() - params.seed_sd * around.std()))
    with timer.stage("region growing"):
        grown, _ = ndimage.label(ct > min(trabecular_hu, cortical_hu), faces)
        start = set(np.unique(grown[cortical]).tolist()) | {int(grown[tuple(v)]) for vs in seeds_kji.values()
                                                            for v in vs}
        start.discard(0)
        bone = np.isin(grown, sorted(start))
        for voxels in hard_seeds(ct, seeds_kji, model).values():
            bone[tuple(voxels.T)] = True
        bone |= _enclosed(bone)
    with timer.stage("graph cut"):
        # bone pieces holding one label's seeds are that fragment; the fragments of a piece holding
        # several labels' seeds are separated by a min-cut on a coarse grid
        pieces, _ = ndimage.label(bone, faces)
        owners: dict[int, set] = {}
        for label, voxels in seeds_kji.items():
            for piece in pieces[tuple(voxels.T)]:
                if piece:
                    owners.setdefault(int(piece), set()).add(label)
        fragments = np.zeros(ct.shape, np.uint8)
        shared = [piece for piece, labels in owners.items() if len(labels) > 1]
        index = {label: i for i, label in enumerate(values)}
        for piece, labels in owners.items():
            if len(labels) == 1:
                fragments[pieces == piece] = index[next(iter(labels))]
        info = {"iterations": 0}
        if shared:
            contested = np.isin(pieces, shared)
            competing = set().union(*(owners[piece] for piece in shared))
            # each label's seeds in the bone (a click in fatty marrow or soft tissue starts nothing)
            in_bone = {k: v[bone[tuple(v.T)]] for k, v in seeds_kji.items() if k in competing}
            if params.one_seed:  # the study's protocol: the cut starts from each fragment's first click
                in_bone = {k: v[:1] for k, v in in_bone.items()}
            cut, info = _graph_cut(ct, contested, in_bone, trabecular_hu, float(np.median(around)), spacing, params)
            cut = np.array([index[k] for k in [0] + [k for k in seeds_kji if k in competing]], np.uint8)[cut]
            fragments[contested] = cut[contested]
    with timer.stage("labels"):
        result = values[fragments]
        keep_seeded_components(result, seeds_kji)
    info.update(cortical_hu=cortical_hu, trabecular_hu=trabecular_hu, bone_voxels=int(bone.sum()))
    return result, info


def _graph_cut(ct: np.ndarray, bone: np.ndarray, seeds_kji: dict, low_hu: float, bone_hu: float, spacing,
               params: RegionGrowParameters) -> tuple[np.ndarray, dict]:
    """Label indices on ``bone`` from each label's seeds: a multi-label min-cut on a grid of
    ``coarse_mm`` whose edges are cheap through dark voxels (joint spaces, fracture gaps: HU near the
    region-growing threshold ``low_hu``, dear at the seeds' typical ``bone_hu`` and above), with a weak
    term of the distance to the nearest seed within the bone, T / (T + scale)."""
    factors = [max(1, int(round(params.coarse_mm / h))) for h in spacing[::-1]]
    coarse_spacing = spacing * np.array(factors[::-1])
    coarse_bone = _block_mean(bone.astype(np.float32), factors) >= 0.5
    coarse_ct = _block_mean(ct, factors)
    starts = {k: np.unique(v // factors, axis=0) for k, v in seeds_kji.items()}
    count = len(starts) + 1
    costs = np.zeros((count,) + coarse_bone.shape, np.float32)
    speed = coarse_bone.astype(np.float32)
    for i, voxels in enumerate(starts.values(), start=1):
        speed[tuple(voxels.T)] = 1.0
        distance = geodesic_distance(speed, coarse_spacing, voxels)
        distance = np.where(np.isfinite(distance), distance, 1e30)
        costs[i] = distance / (distance + params.distance_scale_mm)
    _hard_seeds(costs, starts)
    weight = (np.clip((coarse_ct - low_hu) / max(bone_hu - low_hu, 1.0), 0.01, 1.0) ** 3).astype(np.float32)
    free = coarse_bone.copy()
    for voxels in starts.values():
        free[tuple(voxels.T)] = False
    initial = np.argmin(costs, axis=0).astype(np.uint8)
    candidates = np.ones(costs.shape, bool)
    candidates[0] = False
    flat_costs, flat_candidates = costs.reshape(count, -1), candidates.reshape(count, -1)
    cut_params = CMFParameters(gamma=params.gamma, data_weight=params.data_weight, cc=params.cc,
                               max_iterations=params.max_iterations, tolerance=params.tolerance)
    coarse, info = solve_band(free, initial, lambda f: flat_candidates[:, f], lambda f: flat_costs[:, f],
                              weight, coarse_spacing, cut_params)
    fine = _block_repeat(coarse, factors, ct.shape)
    missing = bone & (fine == 0)
    if missing.any():  # fine bone voxels of a coarse block outside the coarse bone: nearest fragment
        nearest = ndimage.distance_transform_edt(fine == 0, sampling=spacing[::-1], return_distances=False,
                                                 return_indices=True)
        fine[missing] = fine[tuple(index[missing] for index in nearest)]
    return fine, info


# --- entry points -------------------------------------------------------------------------------

@dataclass
class SegmentationResult:
    """``labels``: uint8 label map on the CT's grid (seed labels, 0 background); ``seconds``: wall-clock
    time per stage; ``info``: region of interest, band size, solver iterations, voxels and mL per label,
    ``warnings`` (labels under ``SPECK_ML``, clicks another label overruled: :func:`overruled_clicks`)."""
    labels: sitk.Image
    seconds: dict
    info: dict


def _parameters(cls, options: dict):
    try:
        return cls(**options)
    except TypeError as error:
        names = ", ".join(f.name for f in cls.__dataclass_fields__.values())
        raise InputError(f"segmentation options: {error} (known: {names})") from None


def segment(ct: sitk.Image, seeds: dict, method: str = "cmf", **options) -> SegmentationResult:
    """Segment every seeded fragment of ``ct`` (3D, HU) from ``seeds`` ``{label: (k, 3) LPS mm}``.

    ``method``: ``"cmf"`` (continuous max-flow, :class:`CMFParameters` as ``options``) or
    ``"region-grow"`` (the baseline, :class:`RegionGrowParameters`). Raises InputError on bad seeds
    and when a label comes out empty."""
    if method not in METHODS:
        raise InputError(f"method {method!r}: unknown (choose from {', '.join(METHODS)})")
    if ct.GetDimension() != 3:
        raise InputError(f"CT: expected a 3D image, got {ct.GetDimension()}D")
    if ct.GetNumberOfComponentsPerPixel() != 1:
        raise InputError("CT: expected a scalar image (one value per voxel)")
    params = _parameters(CMFParameters if method == "cmf" else RegionGrowParameters, options)
    timer = StageTimer()
    with timer.stage("input"):
        array = sitk.GetArrayViewFromImage(ct)
        seeds_kji = seed_voxels(ct, seeds, array)
        model = load_intensity_model(params.intensity_model)
        table = bone_probability_table(model)
        threshold = float(HU_RANGE[0] + np.argmax(table > 0.5))
        spacing = tuple(ct.GetSpacing())
        roi = region_of_interest(array, threshold, seeds_kji, spacing, params.roi_margin_mm)
        crop = np.asarray(array[roi], np.float32)
        local = {label: voxels - [s.start for s in roi] for label, voxels in seeds_kji.items()}
    if method == "cmf":
        if params.adapt_intensity:
            model = adapt_to_seeds(model, crop, local, spacing)
        with timer.stage("features"):  # D1 of the whole crop: the first solve's and the reclaim's
            probability = data_probability(crop, model, params)
        detached = np.zeros(crop.shape, np.uint8) if params.reclaim_mm and params.reclaim_detached else None
        labels, info = cmf_segment_array(crop, spacing, local, model, params, timer, probability, detached)
        if params.reclaim_mm:  # the thin plates and tips of bone the regulariser shaved off
            with timer.stage("reclaim"):
                # an innominate contests no bone past the prior's ramp on the other's side (session 30)
                prior = _midline_prior(params, _labels_by_decade(local),
                                       margin_mm=params.bone_midline_mm + params.midline_ramp_mm)
                barred = {} if prior is None else {label: cost > 0
                                                   for label, cost in prior(labels, spacing).items()}
                grow_rim(labels, probability > 0.5, spacing, params.reclaim_mm, detached, barred)
        if params.rim_mm:
            with timer.stage("rim"):
                grow_rim(labels, bone_probability(crop, model) > 0.5, spacing, params.rim_mm)
        if params.fill_cavities:  # last: the plates the reclaim gives back close some cavities' walls
            with timer.stage("cavities"):
                fill_cavities(labels, local, spacing, params.closing_mm, params.cavity_orientations)
    else:
        labels, info = region_grow_array(crop, spacing, local, model, params, timer)
    with timer.stage("output"):
        counts = {label: int(np.count_nonzero(labels == label)) for label in seeds_kji}
        empty = [label for label, n in counts.items() if n == 0]
        if empty:
            raise InputError(f"label {empty[0]} came out empty (its seeds lie in no bone-like region); "
                             f"nothing written")
        volume_ml = {label: n * float(np.prod(spacing)) / 1000.0 for label, n in counts.items()}
        # a label that kept little more than its seeds lost its bone to a neighbour: the user should know
        warnings = [f"label {label}: only {ml:.2f} mL, little more than its seeds (its bone went to "
                    f"another label or is not bone-like); add seeds deeper inside the fragment"
                    for label, ml in volume_ml.items() if ml < SPECK_ML]
        for click in overruled_clicks(labels, local, spacing):
            index = [int(v + part.start) for v, part in zip(click["voxel"], roi)][::-1]
            where = ", ".join(f"{v:.1f}" for v in ct.TransformIndexToPhysicalPoint(index))
            warnings.append(f"label {click['label']}: the click at LPS [{where}] mm kept "
                            f"{click['share']:.0%} of the bone within {OVERRULED_RADIUS_MM:g} mm, label "
                            f"{click['taker']} took the rest; if that is wrong, add clicks on both sides of "
                            f"the contact, farther from it")
        for warning in warnings:
            log.warning(warning)
        full = np.zeros(array.shape, np.uint8)
        full[roi] = labels
        image = sitk.GetImageFromArray(full)
        image.CopyInformation(ct)
    info.update(method=method, roi=[[s.start, s.stop] for s in roi[::-1]], voxels=counts, volume_ml=volume_ml,
                warnings=warnings)
    return SegmentationResult(image, dict(timer.seconds), info)


def segment_files(ct_path, seeds_path, out_path, method: str = "cmf", overwrite: bool = False,
                  **options) -> dict:
    """Read a CT and its seeds, segment, and write the label map atomically (nothing on error).

    Returns ``{"out", "method", "labels", "voxels", "volume_ml", "seconds", "info"}``."""
    if not str(out_path).lower().endswith(io.IMAGE_SUFFIXES):
        raise InputError(f"{out_path}: unsupported label map type (expected one of {', '.join(io.IMAGE_SUFFIXES)})")
    io.check_output(out_path, overwrite)  # before the work, so a refused output costs nothing
    ct = io.read_image(ct_path)
    seeds = io.read_seeds(seeds_path)
    result = segment(ct, seeds, method, **options)
    io.write_image(out_path, result.labels, overwrite=overwrite)
    return {"out": str(out_path), "method": method, "labels": sorted(result.info["voxels"]),
            "voxels": result.info["voxels"],
            "volume_ml": {k: round(v, 3) for k, v in result.info["volume_ml"].items()},
            "seconds": {k: round(v, 3) for k, v in result.seconds.items()}, "info": result.info}
