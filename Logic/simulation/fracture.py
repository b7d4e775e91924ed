"""Fracture simulator (source study section 4.1, after Abdi et al. 2019), with the intraoperative scene.

For one atlas subject: the innominate (both, for bilateral cases) is dissected by random cuboids into
2 or 3 fragments (each >= 5% of its bone and one connected piece); every fragment of a fractured bone is
dislocated by its own random rigid T_d (translation uniform 0-20 mm, rotation 0-15 deg about its
centroid) with collisions rejected; the soft tissue left behind is inpainted; seeds are placed as a
person would click them. The intraoperative scene applies a random partial reduction T_r
(``|T_r| < |T_d|``) and simulates fluoroscopy views of it.
"""

from __future__ import annotations

import logging

import numpy as np
import SimpleITK as sitk
from scipy import ndimage
from scipy.spatial.distance import cdist
from scipy.spatial.transform import Rotation

from fracture_reduction.logic.errors import InputError
from fracture_reduction.logic.geometry import (apply_transform, bounding_box, box_image, invert, moved_box,
                                                partial_volume_rim, resample_image, rigid_matrix, rigid_params,
                                                voxel_centers)
from fracture_reduction.logic.simulation.anatomy import BONE_NAMES, FRAGMENT_BASE, LEFT_INNOMINATE, RIGHT_INNOMINATE
from fracture_reduction.logic.simulation.ct import inpaint

log = logging.getLogger(__name__)
CATEGORIES = {"unilateral-2": (1, 2), "unilateral-3": (1, 3), "bilateral-2": (2, 2)}  # (bones, fragments)
MIN_FRAGMENT_FRACTION = 0.05
MAX_TRANSLATION_MM, MAX_ROTATION_DEG = 20.0, 15.0
MAX_COLLISION_FRACTION = 0.002  # voxels shared with another bone, relative to the fragment
SEED_DEPTH_MM = 4.0
CONTACT_MM = 1.5          # fragments closer than this show no gap in the CT: they are "connected"
CONTACT_MIN_VOXELS = 20   # a contact patch smaller than this does not get its own seed
CONTACT_SEED_MM = 15.0    # a click serves the contact within this distance: one click per ~3 cm of contact
CONTACT_UNSERVED = 0.1    # ... clicked until no more than this fraction of a contact patch is unserved


def check_category(category: str) -> tuple[int, int]:
    if category not in CATEGORIES:
        raise InputError(f"category {category!r}: unknown (choose from {', '.join(CATEGORIES)})")
    return CATEGORIES[category]


# --- dissection ---------------------------------------------------------------------------------

def _random_cuboid(points: np.ndarray, rng) -> np.ndarray:
    """Boolean (N,) of ``points`` inside a random cuboid centred on a random one of them."""
    center = points[rng.integers(len(points))]
    rotation = Rotation.random(random_state=rng.integers(2**31)).as_matrix()
    half = rng.uniform(10.0, 70.0, 3)
    local = (points - center) @ rotation
    return np.all(np.abs(local) <= half, axis=1)


def _single_piece(mask: np.ndarray) -> np.ndarray | None:
    """The mask's largest 26-connected piece if the rest is specks (< 1% of it), else None."""
    components, count = ndimage.label(mask, structure=np.ones((3, 3, 3)))
    if count == 0:
        return None
    sizes = np.bincount(components.ravel())[1:]
    largest = np.argmax(sizes)
    if sizes.sum() - sizes[largest] > 0.01 * sizes[largest]:
        return None
    return components == largest + 1


def dissect(bone_mask: np.ndarray, image: sitk.Image, fragments: int, rng, max_draws: int = 400) -> list:
    """Split a bone mask (z, y, x) into ``fragments`` connected pieces by random cuboids, largest first.

    Specks a cut leaves are given to the neighbouring piece, so the pieces add up to the bone."""
    total = np.count_nonzero(bone_mask)
    points = voxel_centers(image, bone_mask)
    box = bounding_box(bone_mask, pad=1)  # the pieces' work is done in the bone's box
    full, bone_mask = bone_mask, bone_mask[box]
    kji = np.argwhere(bone_mask)
    for _ in range(max_draws):
        assignment = np.zeros(len(points), dtype=int)
        for cut in range(1, fragments):
            inside = _random_cuboid(points, rng) & (assignment == 0)
            assignment[inside] = cut
        pieces = []
        for piece in range(fragments):
            mask = np.zeros_like(bone_mask)
            mask[tuple(kji[assignment == piece].T)] = True
            pieces.append(mask)
        if min(np.count_nonzero(p) for p in pieces) < MIN_FRAGMENT_FRACTION * total:
            continue
        cores = [_single_piece(p) for p in pieces]
        if any(c is None for c in cores):
            continue
        # specks go to the piece whose core is nearest
        nearest = np.argmin(np.stack([ndimage.distance_transform_edt(~c) for c in cores]), axis=0)
        pieces = [bone_mask & (nearest == n) for n in range(fragments)]
        if all(_single_piece(p) is not None for p in pieces):
            placed = []
            for piece in sorted(pieces, key=np.count_nonzero, reverse=True):
                placed.append(np.zeros_like(full))
                placed[-1][box] = piece
            return placed
    raise RuntimeError(f"no admissible {fragments}-fragment dissection in {max_draws} draws")


# --- motions ------------------------------------------------------------------------------------

def random_rigid(rng, max_translation_mm: float, max_rotation_deg: float, center) -> np.ndarray:
    """Rigid motion about ``center``: translation of uniform length in [0, max), rotation of uniform
    angle in [0, max) about a uniformly random axis."""
    direction = rng.normal(size=3)
    axis = rng.normal(size=3)
    translation = direction / np.linalg.norm(direction) * rng.uniform(0, max_translation_mm)
    rotation = axis / np.linalg.norm(axis) * np.radians(rng.uniform(0, max_rotation_deg))
    return rigid_matrix(np.concatenate([translation, rotation]), center)


def partial_reduction(dislocation: np.ndarray, center_preop, fraction: float, rng) -> np.ndarray:
    """A random intermediate reduction T_r (preoperative -> intraoperative) with |T_r| < |T_d|:
    about ``fraction`` of the way back toward the healthy pose, off the straight path by a little."""
    undo = rigid_params(invert(dislocation), center_preop)
    limit_t, limit_r = np.linalg.norm(undo[:3]), np.linalg.norm(undo[3:])
    for _ in range(100):
        params = np.clip(fraction + rng.normal(0, 0.05), 0.05, 0.95) * undo + np.concatenate([rng.normal(0, 1.0, 3), np.radians(rng.normal(0, 1.0, 3))])
        if np.linalg.norm(params[:3]) < limit_t and np.linalg.norm(params[3:]) < limit_r:
            return rigid_matrix(params, center_preop)
    return rigid_matrix(0.5 * undo, center_preop)


def _move_mask(mask: np.ndarray, image: sitk.Image, motion: np.ndarray, source: tuple) -> tuple[np.ndarray, tuple | None]:
    """``mask`` (its true voxels inside the box ``source``) moved by ``motion`` (LPS) on the same grid
    (nearest neighbour), and the box that holds it.

    Only the box the moved mask can reach is resampled: a whole-volume resampling per draw made the
    collision-rejection loop the slowest part of a case."""
    moved = np.zeros(mask.shape, bool)
    target = moved_box(image, source, motion)
    if target is not None:
        reference = box_image(np.zeros([s.stop - s.start for s in target], np.uint8), image, target)
        moving = box_image(mask[source].astype(np.uint8), image, source)
        moved[target] = sitk.GetArrayFromImage(
            resample_image(moving, motion, reference, interpolator=sitk.sitkNearestNeighbor)) > 0
    return moved, target


def dislocate(fragments: list[dict], static: np.ndarray, image: sitk.Image, rng, max_draws: int = 200,
              motion_key: str = "dislocation", draw=None, tolerance: float = MAX_COLLISION_FRACTION) -> None:
    """Give each fragment in ``fragments`` (dicts with ``mask``, ``centroid``) a collision-free random
    motion under ``motion_key``, and its moved mask under ``moved``; ``static`` is everything else."""
    occupied = static.copy()
    for fragment in fragments:
        size = np.count_nonzero(fragment["mask"])
        source = bounding_box(fragment["mask"])
        for _ in range(max_draws):
            motion = draw(fragment) if draw else random_rigid(rng, MAX_TRANSLATION_MM, MAX_ROTATION_DEG,
                                                              fragment["centroid"])
            moved, box = _move_mask(fragment["mask"], image, motion, source)
            if box is None:
                continue
            kept = np.count_nonzero(moved[box])
            collisions = np.count_nonzero(moved[box] & occupied[box])
            if size - kept <= 0.01 * size and collisions <= tolerance * kept:
                break
        else:
            raise RuntimeError(f"fragment {fragment['label']}: no collision-free motion in {max_draws} draws")
        fragment[motion_key], fragment["moved"] = motion, moved
        occupied |= moved


def carried(mask: np.ndarray, bone: np.ndarray) -> np.ndarray:
    """The voxels that move with a fragment ``mask``: its own and its partial-volume rim
    (:func:`geometry.partial_volume_rim` against the other ``bone`` voxels). The X-ray sees the bone in
    the rim too, so it must move with the fragment; the registration's bodies carry the same rim."""
    return mask | partial_volume_rim(mask, bone & ~mask)


def compose_scene(ct: np.ndarray, image: sitk.Image, vacated: np.ndarray, bone: np.ndarray,
                  fragments: list[dict], motion_key: str) -> np.ndarray:
    """CT with ``vacated`` voxels inpainted from the soft tissue around them and each fragment's bone
    pasted at its moved position with its partial-volume rim (:func:`carried`; resampling gives the
    moved copy its new partial volumes).

    ``bone``: the bone voxels of ``ct``. They and their partial-volume rim are not interpolated from:
    a gap left beside a bone that stays is tissue, not a blur of that bone."""
    spacing = image.GetSpacing()
    # the vacated voxels and their partial-volume rim, but not a bone that stays beside them
    hole = ndimage.binary_dilation(vacated, iterations=2) & ~(bone & ~vacated)
    box = bounding_box(hole, pad=12)
    base = ct.astype(np.float32).copy()
    soft_tissue = ~ndimage.binary_dilation(bone[box], iterations=2)
    base[box] = inpaint(base[box], hole[box], spacing, sources=soft_tissue)
    alpha_total = np.zeros(ct.shape, np.float32)
    content = np.zeros(ct.shape, np.float32)
    for fragment in fragments:
        source = bounding_box(fragment["mask"], pad=2)  # the rim and the interpolation's reach
        target = moved_box(image, source, fragment[motion_key])
        if target is None:
            continue
        alpha = carried(fragment["mask"][source], bone[source]).astype(np.float32)
        reference = box_image(np.zeros([s.stop - s.start for s in target], np.float32), image, target)
        moved_alpha, moved_ct = (sitk.GetArrayFromImage(resample_image(
            box_image(values, image, source), fragment[motion_key], reference, default_value=0.0))
            for values in (alpha, ct[source].astype(np.float32)))
        content[target] += moved_alpha * moved_ct
        alpha_total[target] += moved_alpha
    alpha_total = np.clip(alpha_total, 0.0, 1.0)
    blended = base * (1.0 - alpha_total) + content
    return np.clip(np.round(blended), -1024, 3071).astype(np.int16)


# --- seeds --------------------------------------------------------------------------------------

def place_seeds(mask: np.ndarray, image: sitk.Image, count: int, rng, others: np.ndarray | None = None) -> np.ndarray:
    """``count`` seed points (LPS) at least SEED_DEPTH_MM inside ``mask``, spread apart like a person's
    clicks (farthest-point choice among deep voxels); in a fragment too thin for that, its deepest voxel.

    ``others`` (the other fragments' mask): where the fragment touches one of them (within
    CONTACT_MM, no visible gap), more seeds just inside the fragment along each contact patch until
    nearly all of it (1 - CONTACT_UNSERVED) is within CONTACT_SEED_MM of a seed, as the study asks of a
    user for connected fragments (section 3.1: "additional seed points may be placed at the boundaries
    of the fragments")."""
    spacing = np.array(image.GetSpacing()[::-1])
    pad = int(np.ceil(CONTACT_MM / spacing.min())) + 1
    box = bounding_box(mask, pad=pad)
    depth = ndimage.distance_transform_edt(mask[box], sampling=spacing)
    deep = np.argwhere(depth >= SEED_DEPTH_MM)
    if len(deep) == 0:
        deep = np.argwhere(depth >= depth.max() - 1e-6)
    chosen = [deep[rng.integers(len(deep))]]
    for _ in range(count - 1):
        distance = np.min(np.linalg.norm(deep[:, None, :] - np.array(chosen)[None], axis=2), axis=1)
        if distance.max() < 10.0:
            break
        candidates = np.flatnonzero(distance >= 0.7 * distance.max())
        chosen.append(deep[rng.choice(candidates)])
    if others is not None and others[box].any():
        chosen += _contact_seeds(mask[box], others[box], depth, spacing, chosen)
    kji = np.array(chosen, dtype=float) + [s.start for s in box]
    return np.array([image.TransformContinuousIndexToPhysicalPoint(p[::-1].tolist()) for p in kji])


def _contact_seeds(mask: np.ndarray, others: np.ndarray, depth: np.ndarray, spacing, chosen: list) -> list:
    """Seeds (voxel indices in ``mask``'s box) along each patch where ``mask`` touches ``others``.

    Greedy cover, as a person clicks along a fracture line: each new seed is the inner voxel near the
    patch that brings the most of its still unserved voxels within CONTACT_SEED_MM, until at most
    CONTACT_UNSERVED of them are left (corners a person would not click for)."""
    gap = ndimage.distance_transform_edt(~others, sampling=spacing)
    patches, count = ndimage.label(mask & (gap <= CONTACT_MM), structure=np.ones((3, 3, 3)))
    sizes = np.bincount(patches.ravel(), minlength=count + 1)
    # candidates: inside the fragment, at least half the seed depth (or its deepest voxels) below its surface
    inner = np.argwhere(depth >= min(SEED_DEPTH_MM / 2.0, depth.max()))
    scale = np.asarray(spacing, float)
    added = []
    for patch in np.flatnonzero(sizes[1:] >= CONTACT_MIN_VOXELS) + 1:
        points = np.argwhere(patches == patch)[::max(1, int(sizes[patch]) // 2000)] * scale  # <= ~2000, mm
        unserved = cdist(points, np.array(list(chosen) + added) * scale).min(axis=1) > CONTACT_SEED_MM
        to_patch = ndimage.distance_transform_edt(patches != patch, sampling=spacing)[tuple(inner.T)]
        candidates = inner[to_patch <= to_patch.min() + SEED_DEPTH_MM]  # the inner voxels next to the patch
        candidates = candidates[::max(1, len(candidates) // 2000)]
        reach = cdist(candidates * scale, points) <= CONTACT_SEED_MM  # [candidate, point]
        while unserved.mean() > CONTACT_UNSERVED:
            best = int(np.argmax(reach[:, unserved].sum(axis=1)))
            if not reach[best, unserved].any():
                break  # what is left is out of reach of every click next to the patch
            added.append(candidates[best])
            unserved &= ~reach[best]
    return added


# --- the whole case -----------------------------------------------------------------------------

def draw_fracture(atlas: np.ndarray, labels: sitk.Image, category: str, rng, attempts: int = 20) -> list[dict]:
    """Fragments of one case with their masks and motions (healthy ``mask``, ``dislocation``, preoperative
    ``moved``, ``intraoperative`` motion and ``intra_mask``); a dissection whose fragments cannot move
    without collisions (a piece locked in a concavity) is drawn again."""
    bones, pieces = check_category(category)
    fractured = [LEFT_INNOMINATE, RIGHT_INNOMINATE] if bones == 2 else \
        [LEFT_INNOMINATE if rng.uniform() < 0.5 else RIGHT_INNOMINATE]
    static = np.isin(atlas, [b for b in BONE_NAMES if b not in fractured])
    for _ in range(attempts):
        fragments = []
        for bone in BONE_NAMES:
            masks = dissect(atlas == bone, labels, pieces, rng) if bone in fractured else [atlas == bone]
            for number, mask in enumerate(masks):
                fragments.append({"label": FRAGMENT_BASE[bone] + number, "bone": bone, "mask": mask,
                                  "dislocated": bone in fractured, "centroid": voxel_centers(labels, mask).mean(0),
                                  "dislocation": np.eye(4), "intraoperative": np.eye(4),
                                  "moved": mask, "intra_mask": mask})
        moving = [f for f in fragments if f["dislocated"]]
        try:
            dislocate(moving, static, labels, rng)
            # The intraoperative scene starts from the preoperative one. One reduction stage for the
            # case (the surgeon works on all fragments), each fragment near it; fragments pulled apart
            # may touch again on the way back, hence the looser tolerance.
            preop = [dict(f, mask=f["moved"], centroid=apply_transform(f["dislocation"], f["centroid"])[0])
                     for f in moving]
            fraction = rng.uniform(0.2, 0.8)
            dislocate(preop, static, labels, rng, motion_key="intraoperative", tolerance=0.01,
                      draw=lambda f: partial_reduction(f["dislocation"], f["centroid"], fraction, rng))
        except RuntimeError:
            continue
        for f, p in zip(moving, preop):
            f["intraoperative"], f["intra_mask"] = p["intraoperative"], p["moved"]
        return fragments
    raise RuntimeError(f"no admissible {category} fracture in {attempts} attempts")


def simulate_fracture(labels: sitk.Image, ct: sitk.Image, category: str, rng) -> dict:
    """Fractured preoperative and intraoperative scenes of one healthy subject (atlas labels + CT).

    Returns ``ct`` and ``labels`` (preoperative, fragments in the PENGWIN convention),
    ``intraoperative_ct`` and ``intraoperative_labels``, ``seeds`` {label: points}, and ``fragments``
    (list of dicts: label, bone, dislocated, centroid_mm, volume_ml, dislocation, intraoperative)."""
    atlas = sitk.GetArrayFromImage(labels)
    fragments = draw_fracture(atlas, labels, category, rng)
    moving = [f for f in fragments if f["dislocated"]]
    healthy_place = np.any([f["mask"] for f in moving], axis=0)
    preop_place = np.any([f["moved"] for f in moving], axis=0)
    preop_ct = compose_scene(sitk.GetArrayFromImage(ct), labels, healthy_place, atlas > 0, moving, "dislocation")
    preop = [dict(f, mask=f["moved"]) for f in moving]
    intra_ct = compose_scene(preop_ct, labels, preop_place, (atlas > 0) & ~healthy_place | preop_place, preop,
                             "intraoperative")
    # Seeds go where the truth shows each fragment: where moved fragments overlap (the collision
    # tolerance), the label map gives the voxels to the later one, and a seed there would contradict it.
    visible = _label_array(fragments, "moved")
    seeds = {}
    for f in fragments:
        own = visible == f["label"]
        volume_fraction = np.count_nonzero(own) / np.count_nonzero(atlas == f["bone"])
        count = 1 if (not f["dislocated"] or volume_fraction < 0.3) else int(rng.integers(2, 4))
        seeds[f["label"]] = place_seeds(own, labels, count, rng, (visible > 0) & ~own)
    voxel_ml = np.prod(labels.GetSpacing()) / 1e3
    return {"ct": _like(preop_ct, labels), "labels": _like(visible, labels),
            "intraoperative_ct": _like(intra_ct, labels),
            "intraoperative_labels": _like(_label_array(fragments, "intra_mask"), labels),
            "seeds": seeds,
            "fragments": [{"label": f["label"], "bone": BONE_NAMES[f["bone"]], "dislocated": f["dislocated"],
                           "centroid_mm": np.round(voxel_centers(labels, f["moved"]).mean(0), 4).tolist(),
                           "volume_ml": round(np.count_nonzero(f["moved"]) * voxel_ml, 3),
                           "dislocation": np.round(f["dislocation"], 8).tolist(),
                           "intraoperative": np.round(f["intraoperative"], 8).tolist()} for f in fragments]}


def _label_array(fragments: list[dict], key: str) -> np.ndarray:
    array = np.zeros(fragments[0][key].shape, np.uint8)
    for f in fragments:
        array[f[key]] = f["label"]
    return array


def _like(array: np.ndarray, reference: sitk.Image) -> sitk.Image:
    image = sitk.GetImageFromArray(array)
    image.CopyInformation(reference)
    return image
