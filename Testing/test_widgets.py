"""Widgets: the 3D plan view, the 2D guidance view, render_directory and the viewer, on a small
synthetic case written here (ellipsoid bones whose every pose is known), so nothing waits for the
simulator or the other stages. ``write_small_demo`` is shared with test_report.py and
test_slicer_module.py."""

from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk
from scipy import ndimage

from fracture_reduction.logic import io
from fracture_reduction.logic.errors import InputError
from fracture_reduction.logic.geometry import (anatomical_terms, apply_transform, compose, invert, rigid_matrix,
                                               voxel_centers)
from fracture_reduction.logic.projection import fluoroscopy_image, hu_to_attenuation, line_integrals, nominal_view

SPACING = 2.5
SHAPE = (84, 48, 56)  # (i, j, k) voxels: 210 x 120 x 140 mm
# label -> (centre LPS mm, semi-axes mm) at the healthy pose
BONES = {1: ((0.0, 20.0, 10.0), (22.0, 14.0, 30.0)),
         11: ((55.0, 0.0, 0.0), (18.0, 12.0, 34.0)),
         21: ((-55.0, 0.0, 12.0), (18.0, 12.0, 22.0)),
         22: ((-45.0, -10.0, -34.0), (14.0, 10.0, 11.0))}
# healthy -> preoperative; fragment 21 moved 15 mm toward the patient's right, 22 turned and moved
DISLOCATION = {21: rigid_matrix([-15.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
               22: rigid_matrix([-4.0, -8.0, 6.0, 0.0, 0.15, 0.1], BONES[22][0])}
# preoperative -> intraoperative: a partial reduction
INTRAOPERATIVE = {21: rigid_matrix([6.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
                  22: rigid_matrix([2.0, 3.0, -2.0, 0.0, -0.05, 0.0], BONES[22][0])}
BONE_HU, TISSUE_HU = 900.0, 20.0


def _grid() -> sitk.Image:
    image = sitk.Image(SHAPE, sitk.sitkUInt8)
    image.SetSpacing((SPACING,) * 3)
    image.SetOrigin(tuple(-(np.array(SHAPE) - 1) * SPACING / 2))
    return image


def scene_labels(motions: dict) -> sitk.Image:
    """Label map of the ellipsoids, each moved by ``motions[label]`` (identity if absent) from its
    healthy pose: a voxel is inside when its centre, moved back, lies inside the ellipsoid."""
    grid = _grid()
    kji = np.indices(SHAPE[::-1]).reshape(3, -1).T
    points = apply_transform(np.diag([SPACING] * 3 + [1.0]), kji[:, ::-1].astype(float)) + grid.GetOrigin()
    array = np.zeros(len(points), np.uint8)
    for label, (center, axes) in BONES.items():
        back = apply_transform(invert(motions.get(label, np.eye(4))), points)
        array[(((back - center) / axes) ** 2).sum(1) <= 1.0] = label
    image = sitk.GetImageFromArray(array.reshape(SHAPE[::-1]))
    image.CopyInformation(grid)
    return image


def scene_ct(labels: sitk.Image) -> sitk.Image:
    """Uniform bone in a soft-tissue box surrounded by air."""
    array = np.where(sitk.GetArrayViewFromImage(labels) > 0, BONE_HU, TISSUE_HU).astype(np.float32)
    array[:, :, :3] = array[:, :, -3:] = -1000.0
    image = sitk.GetImageFromArray(array)
    image.CopyInformation(labels)
    return image


def centroid(labels: sitk.Image, label: int) -> np.ndarray:
    statistics = sitk.LabelShapeStatisticsImageFilter()
    statistics.Execute(labels)
    return np.array(statistics.GetCentroid(label))


def write_small_demo(folder: Path, detector=(96, 96), pixel_mm=3.2) -> dict:
    """A demo output folder: case/ (case.json, ct, labels, seeds, views), plan/ (the perfect plan:
    inverse dislocations), registration/ (perfect registration and its guidance) and report.json.
    Returns the ground truth used."""
    case, plan_dir, reg_dir = folder / "case", folder / "plan", folder / "registration"
    for path in (case / "views", plan_dir, reg_dir):
        path.mkdir(parents=True)
    preop = scene_labels(DISLOCATION)
    intra_motion = {k: compose(INTRAOPERATIVE[k], DISLOCATION[k]) for k in DISLOCATION}
    intra = scene_labels(intra_motion)
    io.write_image(case / "labels.nii.gz", preop)
    io.write_image(case / "ct.nii.gz", scene_ct(preop))
    io.write_image(case / "intraoperative_labels.nii.gz", intra)
    seeds = {label: apply_transform(DISLOCATION.get(label, np.eye(4)), center) for label, (center, _) in BONES.items()}
    io.write_seeds(case / "seeds.mrk.json", seeds)
    isocenter = np.mean([c for c, _ in BONES.values()], axis=0)
    views, geometries = [], []
    for name in ("ap", "inlet"):
        geometry = nominal_view(name, isocenter, 600.0, 1100.0, detector, pixel_mm)
        true = geometry.moved(rigid_matrix([3.0, -2.0, 1.0, 0.0, 0.0, 0.01], isocenter))
        image = line_integrals(hu_to_attenuation(scene_ct(intra)), true)
        io.write_image(case / "views" / f"{name}.mha", fluoroscopy_image(image, true))
        geometry.save(case / "views" / f"{name}_geometry.json")
        true.save(case / "views" / f"{name}_geometry_true.json")
        geometries.append(true)
        views.append({"name": name, "image": f"views/{name}.mha", "png": f"views/{name}.png",
                      "geometry": f"views/{name}_geometry.json", "true_geometry": f"views/{name}_geometry_true.json"})
    fragments = [{"label": label, "bone": {1: "sacrum", 11: "left_innominate"}.get(label, "right_innominate"),
                  "dislocated": label in DISLOCATION, "centroid_mm": centroid(preop, label).tolist(),
                  "volume_ml": 1.0, "dislocation": DISLOCATION.get(label, np.eye(4)).tolist(),
                  "intraoperative": INTRAOPERATIVE.get(label, np.eye(4)).tolist()} for label in sorted(BONES)]
    io.write_json(case / "case.json", {"format": "fracture-reduction case", "subject": 0, "category": "unilateral-2",
                                       "seed": 0, "fragments": fragments, "views": views})
    plan = {label: invert(DISLOCATION.get(label, np.eye(4))) for label in sorted(BONES)}
    plan_fragments = []
    for f in fragments:
        terms = anatomical_terms(plan[f["label"]], f["centroid_mm"])
        plan_fragments.append({"label": f["label"], "bone": f["bone"], "matrix": plan[f["label"]].tolist(), **terms})
        io.write_transform(plan_dir / f"fragment_{f['label']}.tfm", plan[f["label"]])
    io.write_json(plan_dir / "plan.json", {"method": "adaptive", "seconds": 1.5, "fragments": plan_fragments})
    io.write_image(plan_dir / "planned_labels.nii.gz", scene_labels({}))
    guidance = {label: compose(plan[label], invert(INTRAOPERATIVE.get(label, np.eye(4)))) for label in BONES}
    io.write_json(reg_dir / "registration.json", {
        "seconds": 4.0, "views": [g.to_dict() for g in geometries],
        "fragments": [{"label": k, "matrix": INTRAOPERATIVE.get(k, np.eye(4)).tolist(), "reliable": True} for k in BONES],
        "guidance": [{"label": k, "matrix": g.tolist(),
                      **anatomical_terms(g, apply_transform(INTRAOPERATIVE.get(k, np.eye(4)), centroid(preop, k))[0])}
                     for k, g in guidance.items()]})
    io.write_json(folder / "report.json", {
        "case": {"subject": 0, "category": "unilateral-2", "seed": 0},
        "segmentation": {"method": "cmf", "seconds": 12.5,
                         "fragments": [{"label": k, "dice": 0.97, "hausdorff_mm": 2.5} for k in BONES]},
        "planning": {"method": "adaptive", "seconds": 1.5,
                     "fragments": [{"label": k, "bone": "", "error_translation_mm": 0.0, "error_rotation_deg": 0.0}
                                   for k in BONES]},
        "registration": {"seconds": 4.0, "fragments": [
            {"label": k, "error_translation_mm": 0.0, "error_rotation_deg": 0.0, "error_in_plane_mm": 0.0,
             "error_out_of_plane_mm": 0.0, "reliable": True} for k in BONES]},
        "guidance": {"seconds": 0.1, "fragments": [{"label": k, **anatomical_terms(g, (0, 0, 0))}
                                                   for k, g in guidance.items()]}})
    return {"preop": preop, "intra": intra, "geometries": geometries, "plan": plan, "intra_motion": intra_motion}


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    folder = tmp_path_factory.mktemp("widgets") / "demo"
    return folder, write_small_demo(folder)


@pytest.fixture(scope="module")
def rendered(demo, tmp_path_factory):
    """Everything render_directory makes of the demo folder, and the folder it went to."""
    from fracture_reduction.widgets.render import render_directory
    out = tmp_path_factory.mktemp("rendered")
    return render_directory(demo[0], out, size=(400, 400)), out


# --- colour classes of rendered pixels ------------------------------------------------------------

def color_mask(rgb: np.ndarray, color: str, hue_tolerance: float = 0.04) -> np.ndarray:
    """Pixels of ``color``'s hue (shaded or blended with white, but not grey)."""
    import matplotlib.colors
    target = matplotlib.colors.rgb_to_hsv(matplotlib.colors.to_rgb(color))[0]
    hsv = matplotlib.colors.rgb_to_hsv(rgb[..., :3].astype(float) / 255.0)
    distance = np.abs(hsv[..., 0] - target)
    return (np.minimum(distance, 1 - distance) < hue_tolerance) & (hsv[..., 1] > 0.15) & (hsv[..., 2] > 0.2)


def read_png(path) -> np.ndarray:
    return sitk.GetArrayFromImage(sitk.ReadImage(str(path)))


def test_plan_view_draws_fragments_in_colour_plans_green_and_moves_them_the_planned_way(demo, tmp_path):
    from fracture_reduction.widgets.plan_view import fragment_colors, render_plan
    from fracture_reduction.widgets.scene import PLAN_COLOR, label_surfaces
    _, truth = demo
    surfaces = label_surfaces(truth["preop"])
    colors = fragment_colors(surfaces)
    assert colors[1] == colors[11] != colors[21] != colors[22]  # unfractured bones share the white
    path = render_plan(surfaces, tmp_path / "ap.png", planned=truth["plan"], camera="ap", size=(400, 400))
    rgb = read_png(path)
    assert rgb.shape[:2] == (400, 400)
    red, green = color_mask(rgb, colors[21]), color_mask(rgb, PLAN_COLOR)
    assert red.sum() > 500 and color_mask(rgb, colors[22]).sum() > 100 and green.sum() > 500
    # the plan moves fragment 21 by +15 mm toward the patient's left: to the viewer's right in AP
    shift = np.argwhere(green[:320])[:, 1].mean() - np.argwhere(red[:320])[:, 1].mean()
    assert shift > 3, f"planned pose of 21 not right of its current pose in the AP view (shift {shift:.1f} px)"
    bone = (np.ptp(rgb[..., :3].astype(int), axis=-1) < 40) & (rgb[..., :3].min(-1) > 60) & (rgb[..., :3].min(-1) < 235)
    assert bone.sum() > 1000, "unfractured bones (white, shaded) missing"


def test_camera_presets_look_from_different_sides(demo, tmp_path):
    from fracture_reduction.widgets.plan_view import render_plan
    from fracture_reduction.widgets.scene import label_surfaces
    surfaces = label_surfaces(demo[1]["preop"], values=[11, 21])
    silhouettes = {camera: (read_png(render_plan(surfaces, tmp_path / f"{camera}.png", camera=camera,
                                                 size=(200, 200)))[..., :3].min(-1) < 250)
                   for camera in ("ap", "lateral")}
    # AP sees the two innominates side by side (wide); from the side they overlap (narrow)
    width = {camera: np.ptp(np.argwhere(mask)[:, 1]) for camera, mask in silhouettes.items()}
    assert width["ap"] > 1.5 * width["lateral"], width


def projected_silhouette(labels: sitk.Image, label: int, geometry, shape) -> np.ndarray:
    """Independent truth: the pixels hit by the projected voxel centres of ``label`` (holes closed)."""
    pixels = np.round(geometry.project(fragment_points(labels, label))).astype(int)
    inside = (pixels[:, 0] >= 0) & (pixels[:, 0] < shape[1]) & (pixels[:, 1] >= 0) & (pixels[:, 1] < shape[0])
    mask = np.zeros(shape, bool)
    mask[pixels[inside, 1], pixels[inside, 0]] = True
    return ndimage.binary_closing(mask, iterations=2) | mask


def covers_outline(drawn: np.ndarray, silhouette: np.ndarray, tolerance_px: float = 2.0) -> tuple[float, float]:
    """(share of the silhouette's outline within ``tolerance_px`` of a drawn pixel, share of drawn
    pixels within ``tolerance_px`` of the silhouette)."""
    boundary = silhouette & ~ndimage.binary_erosion(silhouette, border_value=1)
    to_drawn = ndimage.distance_transform_edt(~drawn)
    to_silhouette = ndimage.distance_transform_edt(~silhouette)
    return float(np.mean(to_drawn[boundary] <= tolerance_px)), float(np.mean(to_silhouette[drawn] <= tolerance_px))


def fragment_points(labels: sitk.Image, label: int) -> np.ndarray:
    return voxel_centers(labels, sitk.GetArrayViewFromImage(labels) == label)


def test_guidance_edges_follow_the_registered_fragments_and_the_plan_outline_the_planned_pose(demo):
    from fracture_reduction.widgets.guidance_view import guidance_layers, overlay
    from fracture_reduction.widgets.plan_view import fragment_colors
    folder, truth = demo
    geometry = truth["geometries"][0]
    image = sitk.GetArrayFromImage(io.read_image(folder / "case" / "views" / "ap.mha", dimension=2))
    layers = guidance_layers(image, geometry, io.read_image(folder / "case" / "ct.nii.gz"), truth["preop"],
                             INTRAOPERATIVE, truth["plan"])
    assert set(layers.edges) == set(BONES) and set(layers.outlines) == {21, 22}  # reference bones: no plan
    healthy = scene_labels({})
    for label in (21, 22):
        # Canny finds the outline (and may find inner edges); nothing lies off the fragment
        recall, on_fragment = covers_outline(layers.edges[label], projected_silhouette(truth["intra"], label, geometry, image.shape))
        assert recall > 0.85 and on_fragment > 0.95, f"edges of {label}: outline found {recall:.2f}, on it {on_fragment:.2f}"
        recall, on_plan = covers_outline(layers.outlines[label], projected_silhouette(healthy, label, geometry, image.shape), 2.5)
        assert recall > 0.85 and on_plan > 0.95, f"plan outline of {label}: {recall:.2f}, {on_plan:.2f}"
        wrong, _ = covers_outline(layers.outlines[label], projected_silhouette(truth["intra"], label, geometry, image.shape), 1.0)
        assert wrong < recall, f"plan outline of {label} fits the current pose better than the planned one"
    rgb = overlay(layers, fragment_colors(layers.edges))
    assert color_mask(rgb, fragment_colors(BONES)[21])[layers.edges[21]].mean() > 0.9
    assert 1.5 < geometry.pixel_size / layers.mm_per_pixel < 2.2  # magnification at the pelvis: 1100/600


def test_render_directory_renders_every_view_and_the_report(rendered):
    written, out = rendered
    names = sorted(p.name for p in written)
    assert names == sorted(["plan_ap.png", "plan_lateral.png", "plan_inlet.png", "plan_outlet.png",
                            "guidance_ap.png", "guidance_inlet.png", "report.html"])
    assert all((out / n).stat().st_size > 1000 for n in names)
    guidance = read_png(out / "guidance_ap.png")
    from fracture_reduction.widgets.scene import PLAN_COLOR
    assert color_mask(guidance, PLAN_COLOR).sum() > 50 and color_mask(guidance, "#e6194b").sum() > 50


def test_render_directory_refuses_to_overwrite_before_doing_any_work(rendered, demo):
    from fracture_reduction.widgets.render import render_directory
    written, out = rendered
    before = {p: p.stat().st_mtime_ns for p in written}
    with pytest.raises(InputError, match="already exists"):
        render_directory(demo[0], out)
    assert {p: p.stat().st_mtime_ns for p in written} == before


def test_render_directory_reads_each_kind_of_folder_alone(demo, tmp_path):
    from fracture_reduction.widgets.render import find_sources, render_directory
    folder, _ = demo
    assert find_sources(folder / "case").plan is None
    plan_only = render_directory(folder / "plan", tmp_path / "plan")  # surfaces of planned_labels
    assert sorted(p.name for p in plan_only) == sorted(f"plan_{c}.png" for c in ("ap", "lateral", "inlet", "outlet"))
    with pytest.raises(InputError, match="holds no case.json"):
        render_directory(tmp_path / "plan", tmp_path / "again")


def test_guidance_scenes_take_registration_and_guidance_or_the_ground_truth(demo):
    from fracture_reduction.widgets.render import find_sources, guidance_scenes
    folder, truth = demo
    registered = guidance_scenes(find_sources(folder))
    alone = guidance_scenes(find_sources(folder / "case"))
    assert [v["name"] for v in registered] == [v["name"] for v in alone] == ["ap", "inlet"]
    for with_registration, case_only, geometry in zip(registered, alone, truth["geometries"]):
        assert with_registration["geometry"] == geometry and case_only["geometry"] == geometry
        for label in (21, 22):
            assert np.allclose(with_registration["poses"][label], INTRAOPERATIVE[label])
            assert np.allclose(case_only["poses"][label], INTRAOPERATIVE[label])
            # guidance @ registration is the planned pose; a perfect plan is the healthy pose
            assert np.allclose(with_registration["planned"][label], truth["plan"][label])
            assert np.allclose(case_only["planned"][label], truth["plan"][label])


def test_open_viewer_without_a_display_says_so(demo, monkeypatch):
    from fracture_reduction.widgets.render import open_viewer
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr("sys.platform", "linux")
    with pytest.raises(InputError, match="no display"):
        open_viewer(demo[0])
