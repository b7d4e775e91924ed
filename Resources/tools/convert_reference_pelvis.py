#!/usr/bin/env python3
"""Convert the gias3.examples reference pelvis (subject 2007_5028) into the shipped resources.

Usage::

    python Resources/tools/convert_reference_pelvis.py PATH_TO_WRL_OR_WHEEL --out Resources

``PATH`` is the VRML file ``2007_5028_short_closedsacrum.wrl``, the ``gias3.examples-3.0.0``
wheel (``.whl``), or the directory the wheel was unzipped into. The wheel's LICENSE (MPL-2.0)
is found next to the data (``*.dist-info/LICENSE``) or given with ``--license``.

Steps (deterministic: no random numbers, no timestamps):

1. Parse the three VRML ``IndexedFaceSet`` shapes (small numpy parser; normals are ignored
   and recomputed).
2. Identify the bones by anatomy: the two shapes whose centroids are farthest apart are the
   innominates, the third (between them) is the sacrum. The pubic symphysis is the closest
   approach of the two innominates; each acetabulum is found as the centre of the innominate's
   hemispherical cup (the exterior point whose surroundings are covered by bone over the
   widest solid angle).
3. Find the source axes: lateral = the axis of the innominate-to-innominate centroid offset;
   antero-posterior = the axis nearest the normal of the anterior pelvic plane (pubic tubercles
   and both ASIS: the convex-hull edge of the lateral projection from the pubis to the ASIS);
   supero-inferior = the remaining axis. Signs from cues that must all agree: the sacrum is
   posterior to the symphysis and the plane faces anterior; the ASIS are superior to the
   pubis, the iliac crest end of each innominate is farther from its acetabulum than the
   ischial end (iliac crests superior to the acetabula), the sacral base is wider than the
   apex, the sacrum is superior to the symphysis. Patient left = posterior x superior (LPS is
   right-handed; the source is assumed not mirrored), so the innominate at +x is the left one.
4. Map to LPS (signed axis permutation, det = +1), translate so that the centre of the
   bounding box of the whole pelvis is the origin (millimetres, no scaling).
5. Clean (vtkCleanPolyData, fins removed, pinched edges split, consistent outward normals),
   check the surfaces are closed manifolds, write ``pelvis_reference.vtp`` (binary, zlib) with
   int "bone" cell and point arrays (CTPelvic1K labels: 1 sacrum, 2 right innominate,
   3 left innominate); decimate only if the file exceeds 3 MB (error <= 0.5 mm).
6. Voxelise each closed surface (vtkPolyDataToImageStencil) on a 1 mm LPS grid covering the
   bounding box plus 5 mm, resolve overlaps (the voxel goes to the bone it is deeper inside,
   ties to the lower label), keep each bone one face-connected piece, check the result is
   solid, write ``pelvis_reference_labels.nii.gz`` (uint8) and ``pelvis_reference_NOTICE.txt``.
"""

from __future__ import annotations

import argparse
import re
import sys
import zipfile
from pathlib import Path

import numpy as np
import SimpleITK as sitk
import vtk
from scipy import ndimage
from scipy.spatial import ConvexHull, cKDTree
from vtk.util import numpy_support

WRL_MEMBER = "gias3/examples/fieldwork/fit_whole_pelvis_data/2007_5028_short_closedsacrum.wrl"
LICENSE_MEMBER = "gias3.examples-3.0.0.dist-info/LICENSE"
PACKAGE = "gias3.examples"
PACKAGE_VERSION = "3.0.0"
SUBJECT = "2007_5028"

SACRUM, RIGHT_INNOMINATE, LEFT_INNOMINATE = 1, 2, 3
BONE_NAMES = {SACRUM: "sacrum", RIGHT_INNOMINATE: "right innominate", LEFT_INNOMINATE: "left innominate"}

SPACING_MM = 1.0
MARGIN_MM = 5.0
MAX_VTP_BYTES = 3 * 1024 * 1024
MAX_DECIMATION_ERROR_MM = 0.5
AXIS_NAMES = "xyz"


# --------------------------------------------------------------------------------------------
# Input
# --------------------------------------------------------------------------------------------

def read_inputs(path: Path, license_path: Path | None) -> tuple[str, str]:
    """(VRML text, LICENSE text) from a .wrl file, a wheel or an unzipped wheel directory."""
    if path.is_file() and zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as wheel:
            wrl = wheel.read(WRL_MEMBER).decode("utf-8")
            lic = wheel.read(LICENSE_MEMBER).decode("utf-8") if license_path is None else None
    else:
        wrl_path = path / WRL_MEMBER if path.is_dir() else path
        wrl = wrl_path.read_text(encoding="utf-8")
        lic = None
        if license_path is None:
            for parent in wrl_path.resolve().parents:
                candidates = sorted(parent.glob("gias3.examples-*.dist-info/LICENSE"))
                if candidates:
                    license_path = candidates[0]
                    break
    if lic is None:
        if license_path is None:
            sys.exit("LICENSE of gias3.examples not found next to the data; pass --license")
        lic = Path(license_path).read_text(encoding="utf-8")
    lic = lic.replace("\r\n", "\n")
    if "Mozilla Public License Version 2.0" not in lic:
        sys.exit("the LICENSE found is not the MPL-2.0 text")
    return wrl, lic


def _numbers(text: str, dtype) -> np.ndarray:
    return np.array(text.replace(",", " ").split(), dtype=dtype)


def parse_vrml_shapes(text: str) -> list[dict]:
    """The IndexedFaceSet shapes of a VRML 2.0 file: points (N, 3), triangles (M, 3), colour."""
    if not text.startswith("#VRML V2.0"):
        raise ValueError("not a VRML 2.0 file")
    shapes = []
    blocks = re.split(r"\bShape\s*\{", text)
    for header, block in zip(blocks[:-1], blocks[1:]):
        transform = header[header.rfind("Transform"):] if "Transform" in header else ""
        if re.search(r"\b(translation|rotation|scale|center)\b", transform):
            raise ValueError("Transform fields are not supported by this parser")
        if "IndexedFaceSet" not in block:
            continue
        colour = re.search(r"diffuseColor\s+([-\d.eE+]+)\s+([-\d.eE+]+)\s+([-\d.eE+]+)", block)
        point = re.search(r"\bpoint\s*\[([^\]]*)\]", block)
        index = re.search(r"\bcoordIndex\s*\[([^\]]*)\]", block)
        points = _numbers(point.group(1), float).reshape(-1, 3)
        flat = _numbers(index.group(1), np.int64)
        triangles = []
        for polygon in np.split(flat, np.flatnonzero(flat == -1) + 1):
            polygon = polygon[polygon >= 0]
            for k in range(1, len(polygon) - 1):  # fan triangulation (all faces here are triangles)
                triangles.append((polygon[0], polygon[k], polygon[k + 1]))
        shapes.append({
            "points": points,
            "triangles": np.array(triangles, dtype=np.int64),
            "colour": tuple(float(c) for c in colour.groups()) if colour else None,
        })
    if len(shapes) != 3:
        raise ValueError(f"expected 3 shapes (two innominates and the sacrum), found {len(shapes)}")
    return shapes


# --------------------------------------------------------------------------------------------
# VTK helpers
# --------------------------------------------------------------------------------------------

def to_polydata(points: np.ndarray, triangles: np.ndarray) -> vtk.vtkPolyData:
    poly = vtk.vtkPolyData()
    vtk_points = vtk.vtkPoints()
    vtk_points.SetDataTypeToDouble()
    vtk_points.SetData(numpy_support.numpy_to_vtk(np.ascontiguousarray(points, dtype=np.float64), deep=True))
    poly.SetPoints(vtk_points)
    offsets = np.arange(0, 3 * len(triangles) + 1, 3, dtype=np.int64)
    cell_array = vtk.vtkCellArray()
    cell_array.SetData(numpy_support.numpy_to_vtkIdTypeArray(offsets, deep=True),
                       numpy_support.numpy_to_vtkIdTypeArray(np.ascontiguousarray(triangles.ravel()), deep=True))
    poly.SetPolys(cell_array)
    return poly


def points_of(poly: vtk.vtkPolyData) -> np.ndarray:
    return numpy_support.vtk_to_numpy(poly.GetPoints().GetData()).astype(np.float64)


def triangles_of(poly: vtk.vtkPolyData) -> np.ndarray:
    return numpy_support.vtk_to_numpy(poly.GetPolys().GetConnectivityArray()).reshape(-1, 3).astype(np.int64)


def edge_counts(poly: vtk.vtkPolyData) -> tuple[int, int]:
    """(boundary edges, non-manifold edges)."""
    counts = []
    for boundary in (True, False):
        edges = vtk.vtkFeatureEdges()
        edges.SetInputData(poly)
        edges.FeatureEdgesOff()
        edges.ManifoldEdgesOff()
        edges.SetBoundaryEdges(boundary)
        edges.SetNonManifoldEdges(not boundary)
        edges.Update()
        counts.append(edges.GetOutput().GetNumberOfCells())
    return counts[0], counts[1]


def _clean(poly: vtk.vtkPolyData) -> vtk.vtkPolyData:
    clean = vtk.vtkCleanPolyData()
    clean.SetInputData(poly)
    clean.PointMergingOn()
    clean.SetTolerance(0.0)
    clean.ConvertPolysToLinesOff()  # degenerate triangles are dropped
    clean.ConvertLinesToPointsOff()
    clean.ConvertStripsToPolysOff()
    clean.Update()
    return clean.GetOutput()


def remove_fins(poly: vtk.vtkPolyData) -> tuple[vtk.vtkPolyData, int]:
    """Drop zero-volume fins: triangles repeated on the same three vertices (any orientation)."""
    triangles = triangles_of(poly)
    _, inverse, counts = np.unique(np.sort(triangles, axis=1), axis=0, return_inverse=True,
                                   return_counts=True)
    repeated = counts[inverse.ravel()] > 1
    if not repeated.any():
        return poly, 0
    return _clean(to_polydata(points_of(poly), triangles[~repeated])), int(repeated.sum())


def clean_surface(poly: vtk.vtkPolyData, name: str, repairs: list[str] | None = None) -> vtk.vtkPolyData:
    """Merge duplicate points, drop degenerate cells and fins, close holes if any, orient outward.

    What had to be repaired is appended to ``repairs``."""
    repairs = [] if repairs is None else repairs
    merged = _clean(poly)
    if merged.GetNumberOfPoints() != poly.GetNumberOfPoints() or merged.GetNumberOfCells() != poly.GetNumberOfCells():
        repairs.append(f"{name}: {poly.GetNumberOfPoints() - merged.GetNumberOfPoints()} duplicate points merged, "
                       f"{poly.GetNumberOfCells() - merged.GetNumberOfCells()} degenerate triangles dropped")
    out, fins = remove_fins(merged)
    if fins:
        repairs.append(f"{name}: {fins} fin triangles removed (a zero-volume flap: one triangle twice, "
                       f"opposite orientations)")
    boundary, non_manifold = edge_counts(out)
    if boundary:
        fill = vtk.vtkFillHolesFilter()
        fill.SetInputData(out)
        fill.SetHoleSize(1.0e6)
        fill.Update()
        out = fill.GetOutput()
        repairs.append(f"{name}: {boundary} boundary edges closed (vtkFillHolesFilter)")
        boundary, non_manifold = edge_counts(out)
    if boundary:
        print(f"warning: {name}: {boundary} boundary edges remain (surface not closed)")
    if non_manifold:
        # vtkPolyDataNormals cannot propagate orientation reliably across a pinched edge: split
        # the pinch first, using the source's own (consistent) orientation turned outward
        if not orientation_balanced(out):
            raise RuntimeError(f"{name}: non-manifold and inconsistently oriented; cannot repair")
        if signed_volume(out) < 0:
            out = to_polydata(points_of(out), triangles_of(out)[:, ::-1])
        out, split = split_pinched_edges(out)
        repairs.append(f"{name}: {non_manifold} pinched (non-manifold) edge where the surface touches itself "
                       f"split by duplicating {split} vertices (geometry unchanged)")
    normals = vtk.vtkPolyDataNormals()
    normals.SetInputData(out)
    normals.ConsistencyOn()
    normals.AutoOrientNormalsOn()  # outward, valid for closed manifolds
    normals.SplittingOff()
    normals.ComputePointNormalsOn()
    normals.ComputeCellNormalsOff()
    normals.Update()
    out = normals.GetOutput()
    if signed_volume(out) <= 0:
        raise RuntimeError(f"{name}: surface is not oriented outward")
    if not boundary and not orientation_consistent(out):
        raise RuntimeError(f"{name}: not a consistently oriented closed manifold")
    return out


def _directed_edges(triangles: np.ndarray) -> np.ndarray:
    return np.vstack([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])


def orientation_consistent(poly: vtk.vtkPolyData) -> bool:
    """Every directed edge used once, and its reverse used once (closed, oriented, manifold)."""
    directed = _directed_edges(triangles_of(poly))
    forward = {tuple(e) for e in directed}
    return len(forward) == len(directed) and all((b, a) in forward for a, b in forward)


def orientation_balanced(poly: vtk.vtkPolyData) -> bool:
    """Each undirected edge is used as often in one direction as in the other."""
    directed = _directed_edges(triangles_of(poly))
    keys, counts = np.unique(directed, axis=0, return_counts=True)
    table = {tuple(k): c for k, c in zip(keys.tolist(), counts)}
    return all(table.get((b, a), 0) == c for (a, b), c in table.items())


def split_pinched_edges(poly: vtk.vtkPolyData) -> tuple[vtk.vtkPolyData, int]:
    """Make an outward-oriented closed surface manifold where it touches itself along edges.

    Around an edge shared by 2k triangles, the triangles bounding one solid wedge (the side
    opposite their normals) are paired; then each vertex whose incident triangles form more than
    one fan (linked through manifold edges and those pairs) is duplicated per extra fan.
    Needs consistent outward triangle orientation (normals are recomputed afterwards). The
    geometry is unchanged; the two pieces just touch along the former edge."""
    points = points_of(poly)
    triangles = triangles_of(poly).copy()
    edge_tris: dict[tuple[int, int], list[int]] = {}
    for t, tri in enumerate(triangles):
        for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
            edge_tris.setdefault((min(a, b), max(a, b)), []).append(t)
    links: set[tuple[int, int]] = set()
    for (a, b), tris in edge_tris.items():
        if len(tris) == 2:
            links.add((min(tris), max(tris)))
            continue
        axis = points[b] - points[a]
        axis /= np.linalg.norm(axis)
        u = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        v = np.cross(axis, u)
        fan = []
        for t in tris:
            c = points[[x for x in triangles[t] if x not in (a, b)][0]] - points[a]
            p0, p1, p2 = points[triangles[t]]
            fan.append((float(np.arctan2(c @ v, c @ u)), t, np.cross(p1 - p0, p2 - p0)))
        fan.sort()
        for k in range(len(fan)):
            angle0, t0, n0 = fan[k]
            angle1, t1, _ = fan[(k + 1) % len(fan)]
            middle = angle0 + ((angle1 - angle0) % (2 * np.pi)) / 2
            inside = np.cos(middle) * u + np.sin(middle) * v
            if n0 @ inside < 0:  # wedge between t0 and t1 is solid: they belong to one piece
                links.add((min(t0, t1), max(t0, t1)))
    pinched = {x for e, tris in edge_tris.items() if len(tris) != 2 for x in e}
    new_points, split = [points], 0
    next_id = len(points)
    for vertex in sorted(pinched):
        incident = sorted(np.flatnonzero((triangles == vertex).any(axis=1)).tolist())
        parent = {t: t for t in incident}

        def find(t):
            while parent[t] != t:
                t = parent[t]
            return t
        for t0, t1 in links:
            if t0 in parent and t1 in parent:
                shared = set(triangles[t0].tolist()) & set(triangles[t1].tolist())
                if vertex in shared and len(shared) == 2:  # linked through an edge at the vertex
                    parent[find(t1)] = find(t0)
        groups: dict[int, list[int]] = {}
        for t in incident:
            groups.setdefault(find(t), []).append(t)
        for group in sorted(groups.values())[1:]:
            for t in group:
                triangles[t][triangles[t] == vertex] = next_id
            new_points.append(points[vertex][None])
            next_id += 1
            split += 1
    return to_polydata(np.vstack(new_points), triangles), split


def signed_volume(poly: vtk.vtkPolyData) -> float:
    p = points_of(poly)
    t = triangles_of(poly)
    a, b, c = p[t[:, 0]], p[t[:, 1]], p[t[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def area_weighted_centroid(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    a, b, c = points[triangles[:, 0]], points[triangles[:, 1]], points[triangles[:, 2]]
    areas = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    return (areas[:, None] * (a + b + c) / 3.0).sum(0) / areas.sum()


def surface_samples(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Vertices plus triangle centroids: a dense, deterministic sampling of the surface."""
    return np.vstack([points, points[triangles].mean(axis=1)])


# --------------------------------------------------------------------------------------------
# Anatomy
# --------------------------------------------------------------------------------------------

def fibonacci_sphere(n: int) -> np.ndarray:
    k = np.arange(n) + 0.5
    polar = np.arccos(1.0 - 2.0 * k / n)
    azimuth = np.pi * (1.0 + 5.0 ** 0.5) * k
    return np.column_stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)])


def acetabulum_centre(samples: np.ndarray, grid_mm: float = 4.0, min_depth: float = 18.0,
                      max_depth: float = 32.0, radius: float = 36.0) -> tuple[np.ndarray, float]:
    """Centre of the innominate's acetabular cup (≈ the femoral head centre) and its coverage.

    The acetabulum is the only place where an exterior point 18-32 mm from the bone is
    surrounded by bone over about a hemisphere: score each grid point by the fraction of
    directions (200 bins) in which bone lies within ``radius``.
    """
    tree = cKDTree(samples)
    lo, hi = samples.min(0) - max_depth, samples.max(0) + max_depth
    axes = [np.arange(lo[i], hi[i] + grid_mm, grid_mm) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    depth, _ = tree.query(grid)
    candidates = grid[(depth >= min_depth) & (depth <= max_depth)]
    bins = fibonacci_sphere(200)
    best, best_score = None, -1.0
    for centre, neighbours in zip(candidates, tree.query_ball_point(candidates, radius)):
        if len(neighbours) < 20:
            continue
        d = samples[np.sort(neighbours)] - centre
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        score = np.unique(np.argmax(d @ bins.T, axis=1)).size / len(bins)
        if score > best_score + 1e-12:
            best, best_score = centre, score
    return best, best_score


def anterior_pelvic_plane(samples: np.ndarray, symphysis: np.ndarray, lateral_axis: int,
                          midline: float) -> dict:
    """Anterior pelvic plane (the plane a pelvis lying face down rests on: pubic tubercles and
    both anterior superior iliac spines) from the convex hull of the lateral projection.

    Of the two long hull edges leaving the pubic region, the one reaching the ASIS ends far
    from the midline; the other reaches the ischial tuberosity, close to the midline.
    Returns the outward (anterior) normal and the in-plane pubis-to-ASIS (superior) direction
    as 3-vectors with no lateral component."""
    plane_axes = [a for a in range(3) if a != lateral_axis]
    flat = samples[:, plane_axes]
    hull = ConvexHull(flat)
    pubic = np.linalg.norm(flat - symphysis[plane_axes], axis=1) <= 30.0
    centroid2 = flat[hull.vertices].mean(0)
    candidates = []
    for a, b in hull.simplices:
        if pubic[a] == pubic[b]:
            continue
        near, far = (a, b) if pubic[a] else (b, a)
        edge = flat[far] - flat[near]
        normal = np.array([edge[1], -edge[0]]) / np.linalg.norm(edge)
        if np.dot(normal, flat[near] - centroid2) < 0:
            normal = -normal
        candidates.append((abs(samples[far, lateral_axis] - midline), near, far, normal, edge))
    if len(candidates) < 2:
        raise RuntimeError("cannot find the anterior pelvic plane")
    lateral_offset, near, far, normal, edge = max(candidates, key=lambda c: c[0])
    anterior = np.zeros(3)
    anterior[plane_axes] = normal
    superior = np.zeros(3)
    superior[plane_axes] = edge / np.linalg.norm(edge)
    return {"anterior": anterior, "superior": superior, "pubis": samples[near], "asis": samples[far],
            "asis_offset": float(lateral_offset),
            "other_offsets": sorted(float(c[0]) for c in candidates)[:-1]}


def identify_and_orient(shapes: list[dict]) -> dict:
    """Bone labels per shape and the source-to-LPS rotation, all from anatomy."""
    centroids = [area_weighted_centroid(s["points"], s["triangles"]) for s in shapes]
    samples = [surface_samples(s["points"], s["triangles"]) for s in shapes]
    pairs = [(0, 1), (0, 2), (1, 2)]
    i, j = max(pairs, key=lambda p: np.linalg.norm(centroids[p[0]] - centroids[p[1]]))
    sacrum = ({0, 1, 2} - {i, j}).pop()
    # the sacrum lies between the innominates along the line joining them
    line = centroids[j] - centroids[i]
    s = float(np.dot(centroids[sacrum] - centroids[i], line) / np.dot(line, line))
    if not 0.25 < s < 0.75:
        raise RuntimeError("the shape taken for the sacrum is not between the other two")
    lateral_axis = int(np.argmax(np.abs(line)))
    midline = 0.5 * (centroids[i][lateral_axis] + centroids[j][lateral_axis])

    # pubic symphysis: closest approach of the two innominates
    dist, idx = cKDTree(samples[j]).query(samples[i])
    n = int(np.argmin(dist))
    symphysis = 0.5 * (samples[i][n] + samples[j][idx[n]])
    if dist[n] > 20.0:
        raise RuntimeError(f"innominates never come closer than {dist[n]:.1f} mm: no symphysis found")

    # which source axis is antero-posterior and which supero-inferior: anterior pelvic plane
    app = anterior_pelvic_plane(np.vstack([samples[i], samples[j]]), symphysis, lateral_axis, midline)
    remaining = [a for a in range(3) if a != lateral_axis]
    ap_axis = max(remaining, key=lambda a: abs(app["anterior"][a]))
    si_axis = [a for a in remaining if a != ap_axis][0]
    tilt = float(np.degrees(np.arctan2(abs(app["anterior"][si_axis]), abs(app["anterior"][ap_axis]))))

    # signs, each from several anatomical cues that must agree
    to_sacrum = centroids[sacrum] - symphysis
    posterior_votes = {
        "sacrum posterior to the pubic symphysis": to_sacrum[ap_axis] > 0,
        "anterior pelvic plane faces anterior": app["anterior"][ap_axis] < 0,
    }
    acetabula = {}
    superior_votes = {"ASIS superior to the pubic tubercle (anterior pelvic plane)": app["superior"][si_axis] > 0}
    for k in (i, j):
        centre, coverage = acetabulum_centre(samples[k])
        acetabula[k] = (centre, coverage)
        if abs(centre[lateral_axis] - midline) <= abs(centroids[k][lateral_axis] - midline):
            raise RuntimeError("acetabulum not found on the lateral side of an innominate")
        top, bottom = samples[k][:, si_axis].max(), samples[k][:, si_axis].min()
        # the iliac crest end is the far end from the acetabulum (ischial end is the near end)
        superior_votes[f"iliac crest superior to acetabulum (shape {k + 1})"] = \
            (top - centre[si_axis]) > (centre[si_axis] - bottom)
    z = samples[sacrum][:, si_axis]
    z_lo, z_hi = np.quantile(z, [0.2, 0.8])
    width_hi = float(np.ptp(samples[sacrum][z >= z_hi, lateral_axis]))
    width_lo = float(np.ptp(samples[sacrum][z <= z_lo, lateral_axis]))
    superior_votes["sacral base wider than sacral apex"] = width_hi > width_lo
    superior_votes["sacrum superior to the pubic symphysis"] = to_sacrum[si_axis] > 0
    for name, votes in (("posterior", posterior_votes), ("superior", superior_votes)):
        if len(set(votes.values())) != 1:
            raise RuntimeError(f"anatomical cues disagree on the {name} direction: {votes}")
    posterior_sign = 1.0 if posterior_votes["sacrum posterior to the pubic symphysis"] else -1.0
    superior_sign = 1.0 if superior_votes["sacrum superior to the pubic symphysis"] else -1.0

    posterior = np.zeros(3)
    posterior[ap_axis] = posterior_sign
    superior = np.zeros(3)
    superior[si_axis] = superior_sign
    left = np.cross(posterior, superior)  # LPS is right-handed: L = P x S
    rotation = np.vstack([left, posterior, superior])  # rows: LPS axes in source coordinates
    assert abs(np.linalg.det(rotation) - 1.0) < 1e-12

    labels = {sacrum: SACRUM}
    if np.dot(centroids[j] - centroids[i], left) > 0:
        labels[j], labels[i] = LEFT_INNOMINATE, RIGHT_INNOMINATE
    else:
        labels[i], labels[j] = LEFT_INNOMINATE, RIGHT_INNOMINATE
    return {
        "labels": labels,
        "rotation": rotation,
        "centroids": centroids,
        "symphysis": symphysis,
        "symphysis_gap": float(dist[n]),
        "acetabula": acetabula,
        "app": app,
        "tilt_deg": tilt,
        "sacrum_widths": (width_hi, width_lo),
        "votes": {**posterior_votes, **superior_votes},
    }


def describe_axis(row: np.ndarray) -> str:
    a = int(np.argmax(np.abs(row)))
    return ("+" if row[a] > 0 else "-") + AXIS_NAMES[a]


# --------------------------------------------------------------------------------------------
# Outputs
# --------------------------------------------------------------------------------------------

def combine(surfaces: dict[int, vtk.vtkPolyData]) -> vtk.vtkPolyData:
    append = vtk.vtkAppendPolyData()
    for label in sorted(surfaces):
        poly = vtk.vtkPolyData()
        poly.DeepCopy(surfaces[label])
        for data, count in ((poly.GetPointData(), poly.GetNumberOfPoints()),
                            (poly.GetCellData(), poly.GetNumberOfCells())):
            array = numpy_support.numpy_to_vtk(np.full(count, label, dtype=np.int32), deep=True,
                                               array_type=vtk.VTK_INT)
            array.SetName("bone")
            data.AddArray(array)
        append.AddInputData(poly)
    append.Update()
    out = vtk.vtkPolyData()
    out.DeepCopy(append.GetOutput())
    out.GetPointData().SetActiveScalars("bone")
    return out


def write_vtp(poly: vtk.vtkPolyData, path: Path) -> None:
    writer = vtk.vtkXMLPolyDataWriter()
    writer.SetFileName(str(path))
    writer.SetInputData(poly)
    writer.SetDataModeToAppended()
    writer.EncodeAppendedDataOff()
    writer.SetCompressorTypeToZLib()
    writer.SetCompressionLevel(9)
    writer.SetHeaderTypeToUInt64()
    if not writer.Write():
        raise RuntimeError(f"could not write {path}")


def max_surface_distance(reference: vtk.vtkPolyData, other: vtk.vtkPolyData) -> float:
    """Symmetric max vertex-to-surface distance (mm)."""
    worst = 0.0
    for a, b in ((reference, other), (other, reference)):
        implicit = vtk.vtkImplicitPolyDataDistance()
        implicit.SetInput(b)
        pts = points_of(a)
        worst = max(worst, max(abs(implicit.EvaluateFunction(*p)) for p in pts))
    return worst


def decimate_if_large(surfaces: dict[int, vtk.vtkPolyData], path: Path) -> tuple[dict, str]:
    """Re-write with decimated surfaces while the file is over MAX_VTP_BYTES (≤ 0.5 mm error)."""
    if path.stat().st_size <= MAX_VTP_BYTES:
        return surfaces, "not decimated (file under 3 MB)"
    for keep in (0.75, 0.5, 0.35, 0.25):
        decimated = {}
        for label, poly in surfaces.items():
            dec = vtk.vtkQuadricDecimation()
            dec.SetInputData(poly)
            dec.SetTargetReduction(1.0 - keep)
            dec.VolumePreservationOn()
            dec.Update()
            decimated[label] = clean_surface(dec.GetOutput(), BONE_NAMES[label], [])
        error = max(max_surface_distance(surfaces[k], decimated[k]) for k in surfaces)
        if error > MAX_DECIMATION_ERROR_MM:
            raise RuntimeError(f"cannot shrink the .vtp under {MAX_VTP_BYTES} bytes: keeping {keep:.0%} "
                               f"of the triangles already moves the surface {error:.2f} mm")
        write_vtp(combine(decimated), path)
        if path.stat().st_size <= MAX_VTP_BYTES:
            return decimated, f"quadric decimation to {keep:.0%} of the triangles (max error {error:.2f} mm)"
    raise RuntimeError(f"cannot shrink the .vtp under {MAX_VTP_BYTES} bytes within {MAX_DECIMATION_ERROR_MM} mm")


def voxelise(surfaces: dict[int, vtk.vtkPolyData], bounds_min: np.ndarray, bounds_max: np.ndarray):
    """Label map (z, y, x) uint8, its origin, the overlap count and the island voxels dropped."""
    origin = np.floor((bounds_min - MARGIN_MM) / SPACING_MM) * SPACING_MM
    top = np.ceil((bounds_max + MARGIN_MM) / SPACING_MM) * SPACING_MM
    size = np.round((top - origin) / SPACING_MM).astype(int) + 1
    masks = {}
    for label in sorted(surfaces):
        stencil = vtk.vtkPolyDataToImageStencil()
        stencil.SetInputData(surfaces[label])
        stencil.SetOutputOrigin(*origin)
        stencil.SetOutputSpacing(SPACING_MM, SPACING_MM, SPACING_MM)
        stencil.SetOutputWholeExtent(0, size[0] - 1, 0, size[1] - 1, 0, size[2] - 1)
        stencil.SetTolerance(0.0)
        to_image = vtk.vtkImageStencilToImage()
        to_image.SetInputConnection(stencil.GetOutputPort())
        to_image.SetInsideValue(1)
        to_image.SetOutsideValue(0)
        to_image.SetOutputScalarTypeToUnsignedChar()
        to_image.Update()
        image = to_image.GetOutput()
        array = numpy_support.vtk_to_numpy(image.GetPointData().GetScalars())
        masks[label] = array.reshape(size[2], size[1], size[0]).astype(bool)
    stacked = np.stack([masks[k] for k in sorted(masks)])
    claimed = stacked.sum(0)
    overlap = int((claimed > 1).sum())
    labels = np.zeros(claimed.shape, dtype=np.uint8)
    order = sorted(masks)
    if overlap:
        depth = np.stack([ndimage.distance_transform_edt(masks[k]) for k in order])
        winner = np.argmax(depth, axis=0)  # ties: first (lowest) label
        labels[claimed > 0] = np.array(order, dtype=np.uint8)[winner[claimed > 0]]
    else:
        for k in order:
            labels[masks[k]] = k
    # one face-connected piece per bone: voxels touching the rest only by an edge or a corner
    # (where a surface touches itself) would be separate components for 6-connectivity tools
    islands = {}
    for k in order:
        components, count = ndimage.label(labels == k)
        if count > 1:
            sizes = np.bincount(components.ravel())[1:]
            keep = int(np.argmax(sizes)) + 1
            dropped = int(sizes.sum() - sizes[keep - 1])
            if dropped > 100:
                raise RuntimeError(f"{BONE_NAMES[k]}: voxelised into several pieces ({sorted(sizes)})")
            labels[(components != keep) & (components > 0)] = 0
            islands[k] = dropped
    return labels, origin, overlap, islands


def mesh_volume(poly: vtk.vtkPolyData) -> float:
    props = vtk.vtkMassProperties()
    props.SetInputData(poly)
    props.Update()
    return props.GetVolume()


NOTICE_TEMPLATE = """\
Reference pelvis anatomy: pelvis_reference.vtp, pelvis_reference_labels.nii.gz
==============================================================================

Source
------
PyPI package {package} {version} (wheel gias3.examples-{version}-py3-none-any.whl), file
    {member}
subject {subject}: triangulated bone surfaces (VRML 2.0 IndexedFaceSet, millimetres) of the left
innominate, the right innominate and the (closed) sacrum of one adult pelvis CT.
(The package's summary: "Examples for GIAS3".)

Licence
-------
The data are distributed under the Mozilla Public License, v. 2.0 (MPL-2.0); the converted files
are Modifications of a Covered Software file and remain under MPL-2.0. The full licence text from
the wheel's {license_member} is reproduced at the end of this notice.

Conversion (Resources/tools/convert_reference_pelvis.py)
--------------------------------------------------------
- Shapes identified by anatomy (not by colour): the two shapes whose centroids are farthest apart
  are the innominates (they meet at the pubic symphysis, closest approach {gap:.1f} mm), the one
  between them is the sacrum; each innominate's acetabulum (the hemispherical cup, found as the
  exterior point surrounded by bone over the widest solid angle) opens away from the midline.
{shape_lines}
- Source frame axes from anatomy: lateral = the axis of the innominate-to-innominate offset;
  antero-posterior = the axis nearest the normal of the anterior pelvic plane (pubic tubercles and
  both anterior superior iliac spines; the plane is tilted {tilt:.1f} deg from that axis in the
  source CT frame, and this tilt is kept); supero-inferior = the remaining axis. Signs, each from
  cues that all agree:
{vote_lines}
  Patient left = posterior x superior (LPS is right-handed; the source frame is taken as a
  proper, unmirrored frame), so the innominate at +x is the left one.
- Axis mapping to LPS (+x patient left, +y posterior, +z superior):
  LPS x = source {ax}, LPS y = source {ay}, LPS z = source {az} (a pure axis permutation/sign
  change, det +1; no rotation otherwise, no scaling).
- Centring: p_LPS = R p_source + t with t = {translation} mm, so that the centre of the
  bounding box of the whole pelvis is the origin. Units: millimetres.
- Meshes: duplicate points merged and degenerate cells removed (vtkCleanPolyData), repairs:
{repair_lines}
  then consistent outward normals (vtkPolyDataNormals). Every surface is now a closed,
  consistently oriented 2-manifold. {decimation}.
  Arrays "bone" (int32, point and cell data) hold the CTPelvic1K labels: 1 sacrum,
  2 right innominate, 3 left innominate.
- Label map: each closed surface voxelised with vtkPolyDataToImageStencil (voxel centres inside
  the surface get the bone's label), 1.0 mm isotropic, identity direction, LPS, origin
  {origin} mm, size {size} voxels (pelvis bounding box plus 5 mm), uint8, 0 background.
  Voxels inside more than one surface: {overlap} (each given to the bone it lies deeper inside,
  ties to the lower label). Each bone is kept as one face-connected (6-connected) piece; voxels
  joined to it only by an edge or corner are dropped: {islands}.
  Volumes (label map / closed mesh): {volumes}.

Mozilla Public License Version 2.0 (full text, copied from the wheel)
=====================================================================

{license}"""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("source", type=Path, help="the .wrl file, the gias3.examples wheel or its unzipped directory")
    parser.add_argument("--out", type=Path, default=Path("Resources"), help="output directory (default: Resources)")
    parser.add_argument("--license", type=Path, default=None, help="gias3.examples LICENSE file (if not found automatically)")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    wrl, license_text = read_inputs(args.source, args.license)
    shapes = parse_vrml_shapes(wrl)
    anatomy = identify_and_orient(shapes)
    rotation = anatomy["rotation"]
    labels = anatomy["labels"]

    mapped = {labels[k]: shapes[k]["points"] @ rotation.T for k in range(3)}
    all_points = np.vstack(list(mapped.values()))
    centre = 0.5 * (all_points.min(0) + all_points.max(0))
    surfaces, repairs = {}, []
    for k, shape in enumerate(shapes):
        label = labels[k]
        poly = to_polydata(mapped[label] - centre, shape["triangles"])
        surfaces[label] = clean_surface(poly, BONE_NAMES[label], repairs)
        boundary, non_manifold = edge_counts(surfaces[label])
        print(f"shape {k} (colour {shape['colour']}): {BONE_NAMES[label]} (label {label}), "
              f"{surfaces[label].GetNumberOfPoints()} points, {surfaces[label].GetNumberOfCells()} triangles, "
              f"boundary/non-manifold edges {boundary}/{non_manifold}")

    for repair in repairs:
        print("repaired", repair)
    vtp_path = args.out / "pelvis_reference.vtp"
    write_vtp(combine(surfaces), vtp_path)
    surfaces, decimation = decimate_if_large(surfaces, vtp_path)

    pts = np.vstack([points_of(p) for p in surfaces.values()])
    label_map, origin, overlap, islands = voxelise(surfaces, pts.min(0), pts.max(0))
    voxel_ml = SPACING_MM ** 3 / 1000.0
    volume_lines = []
    for label in sorted(surfaces):
        mask = label_map == label
        filled = ndimage.binary_fill_holes(mask)
        _, components = ndimage.label(mask)  # face connectivity
        vol = mask.sum() * voxel_ml
        mesh_ml = mesh_volume(surfaces[label]) / 1000.0
        print(f"{BONE_NAMES[label]}: {vol:.1f} mL voxels, {mesh_ml:.1f} mL mesh, "
              f"{int(filled.sum() - mask.sum())} interior holes, {components} component(s)")
        if filled.sum() != mask.sum() or components != 1 or abs(vol - mesh_ml) > 0.05 * mesh_ml:
            raise RuntimeError(f"{BONE_NAMES[label]}: voxelisation is not a single solid")
        volume_lines.append(f"{BONE_NAMES[label]} {vol:.1f} / {mesh_ml:.1f} mL")
    print(f"voxels inside more than one surface: {overlap}")
    island_text = ", ".join(f"{BONE_NAMES[k]} {n}" for k, n in islands.items()) or "none"
    print(f"face-disconnected island voxels dropped: {island_text}")

    image = sitk.GetImageFromArray(label_map)
    image.SetOrigin(tuple(float(v) for v in origin))
    image.SetSpacing((SPACING_MM,) * 3)
    image.SetDirection((1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0))
    sitk.WriteImage(image, str(args.out / "pelvis_reference_labels.nii.gz"), useCompression=True)

    shape_lines = "\n".join(
        f"  shape {k + 1} of 3 (diffuseColor {' '.join(f'{c:g}' for c in shapes[k]['colour'])}): "
        f"{BONE_NAMES[labels[k]]}, label {labels[k]}"
        for k in range(3))
    notice = NOTICE_TEMPLATE.format(
        package=PACKAGE, version=PACKAGE_VERSION, member=WRL_MEMBER, subject=SUBJECT,
        license_member=LICENSE_MEMBER, shape_lines=shape_lines,
        gap=anatomy["symphysis_gap"], tilt=anatomy["tilt_deg"],
        vote_lines="\n".join(f"    - {name}" for name in anatomy["votes"]),
        ax=describe_axis(rotation[0]), ay=describe_axis(rotation[1]), az=describe_axis(rotation[2]),
        translation="(" + ", ".join(f"{-c:.3f}" for c in centre) + ")",
        decimation=decimation[0].upper() + decimation[1:],
        repair_lines="\n".join(f"    - {r}" for r in repairs) or "    - none needed",
        origin="(" + ", ".join(f"{v:g}" for v in origin) + ")",
        size=" x ".join(str(s) for s in label_map.shape[::-1]),
        overlap=overlap, islands=island_text, volumes="; ".join(volume_lines),
        license=license_text.rstrip() + "\n")
    (args.out / "pelvis_reference_NOTICE.txt").write_text(notice, encoding="utf-8")

    print("axis mapping: LPS x = source %s, y = source %s, z = source %s"
          % tuple(describe_axis(r) for r in rotation))
    for k, (c, cov) in anatomy["acetabula"].items():
        print(f"acetabulum of {BONE_NAMES[labels[k]]}: source {np.round(c, 1)}, cup coverage {cov:.2f}")
    app = anatomy["app"]
    print(f"anterior pelvic plane: pubis {np.round(app['pubis'], 1)}, ASIS {np.round(app['asis'], 1)} "
          f"({app['asis_offset']:.0f} mm from the midline; other edge {np.round(app['other_offsets'], 0)} mm), "
          f"tilt {anatomy['tilt_deg']:.1f} deg")
    print(f"sacral widths base/apex: {anatomy['sacrum_widths'][0]:.0f}/{anatomy['sacrum_widths'][1]:.0f} mm")
    print(f"pubic symphysis (source): {np.round(anatomy['symphysis'], 1)}, gap {anatomy['symphysis_gap']:.1f} mm")
    for name in ("pelvis_reference.vtp", "pelvis_reference_labels.nii.gz", "pelvis_reference_NOTICE.txt"):
        print(f"{name}: {(args.out / name).stat().st_size} bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
