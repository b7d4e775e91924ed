"""The HTML case report: tables from report.json and plan.json, self-contained images, and that it
really renders: headless Chromium draws the embedded renderings (checked from a screenshot's pixels)."""

import base64
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from fracture_reduction.logic import io
from fracture_reduction.logic.errors import InputError
from test_widgets import color_mask, write_small_demo

CHROMIUM = next((path for path in ("/usr/bin/chromium", shutil.which("chromium") or "",
                                   shutil.which("chromium-browser") or "") if path and Path(path).exists()), None)


class Tables(HTMLParser):
    """Every table of a page as a list of rows of cell texts, and every img src."""

    def __init__(self):
        super().__init__()
        self.tables, self.images, self._cell = [], [], None

    def handle_starttag(self, tag, attrs):
        if tag == "table":
            self.tables.append([])
        elif tag == "tr":
            self.tables[-1].append([])
        elif tag in ("td", "th"):
            self._cell = ""
        elif tag == "img":
            self.images.append(dict(attrs)["src"])

    def handle_data(self, data):
        if self._cell is not None:
            self._cell += data

    def handle_endtag(self, tag):
        if tag in ("td", "th"):
            self.tables[-1][-1].append(self._cell.strip())
            self._cell = None


@pytest.fixture(scope="module")
def demo_report(tmp_path_factory):
    """The small demo folder with a plan rendering and a guidance rendering of it."""
    from fracture_reduction.widgets.render import guidance_scenes, find_sources
    from fracture_reduction.widgets.guidance_view import guidance_layers, render_guidance
    from fracture_reduction.widgets.plan_view import render_plan
    from fracture_reduction.widgets.scene import label_surfaces
    folder = tmp_path_factory.mktemp("report") / "demo"
    truth = write_small_demo(folder)
    images = {"plan ap": render_plan(label_surfaces(truth["preop"]), folder / "plan_ap.png",
                                     planned=truth["plan"], size=(420, 420))}
    view = guidance_scenes(find_sources(folder))[0]
    layers = guidance_layers(view["image"], view["geometry"], io.read_image(folder / "case" / "ct.nii.gz"),
                             truth["preop"], view["poses"], view["planned"])
    images["guidance ap"] = render_guidance(layers, folder / "guidance_ap.png", view["title"], (420, 460))
    return folder, {name: Path(path) for name, path in images.items()}


def test_report_has_the_plan_in_anatomical_terms_and_every_section(demo_report, tmp_path):
    from fracture_reduction.widgets.report import merge_plan_terms, write_report
    folder, images = demo_report
    report = merge_plan_terms(io.read_json(folder / "report.json"), io.read_json(folder / "plan" / "plan.json"))
    path = write_report(report, images, tmp_path / "report.html")
    page = Tables()
    page.feed(path.read_text())
    headings = [table[0] for table in page.tables]
    plan = next(t for t, h in zip(page.tables, headings) if "LR mm" in h)
    assert plan[0][:8] == ["fragment", "bone", "LR mm", "AP mm", "SI mm", "rot LR deg", "rot AP deg", "rot SI deg"]
    row = {r[0]: r for r in plan[1:]}
    # fragment 21 was dislocated 15 mm toward the patient's right: the plan moves it 15 mm toward the left
    assert [float(v) for v in row["21"][2:8]] == pytest.approx([15, 0, 0, 0, 0, 0], abs=0.01)
    assert row["22"][1] == "right_innominate" and float(row["22"][6]) == pytest.approx(-np.degrees(0.15), abs=0.6)
    assert any("Dice" in h for h in headings) and any("out-of-plane mm" in h for h in headings)
    timings = next(t for t, h in zip(page.tables, headings) if h == ["stage", "seconds"])
    assert {r[0]: float(r[1]) for r in timings[1:]} == {"segmentation": 12.5, "planning": 1.5,
                                                        "registration": 4.0, "guidance": 0.1}
    # self-contained: every image is embedded, byte for byte
    assert len(page.images) == 2 and not re.search(r'(src|href)="(?!data:)', path.read_text())
    assert base64.b64decode(page.images[0].split(",", 1)[1]) == images["plan ap"].read_bytes()


def test_report_lists_each_stages_warnings_escaped(tmp_path):
    from fracture_reduction.widgets.report import report_html
    report = {"segmentation": {"method": "cmf", "seconds": 1.0, "fragments": [{"label": 1, "dice": 0.9}],
                               "warnings": ["label 1: only 0.00 mL, little more than its seeds"]},
              "registration": {"seconds": 2.0, "fragments": [], "warnings": ["fragment 22: GO <0.1>"]},
              "planning": {"method": "adaptive", "seconds": 1.0, "fragments": []}}
    page = report_html(report, {})
    assert page.count('<ul class="warnings">') == 2
    assert "<li>label 1: only 0.00 mL, little more than its seeds</li>" in page
    assert "GO &lt;0.1&gt;" in page and "<0.1>" not in page


def test_report_rejects_a_missing_image_and_an_existing_output(demo_report, tmp_path):
    from fracture_reduction.widgets.report import write_report
    folder, images = demo_report
    with pytest.raises(InputError, match="does not exist"):
        write_report(folder / "report.json", {"gone": tmp_path / "gone.png"}, tmp_path / "r.html")
    write_report(folder / "report.json", {}, tmp_path / "r.html")
    with pytest.raises(InputError, match="already exists"):
        write_report(folder / "report.json", {}, tmp_path / "r.html")


def screenshot(page: Path, out: Path, scratch: Path, size=(1300, 2400)) -> np.ndarray:
    """RGB pixels of ``page`` drawn by headless Chromium."""
    command = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
               "--disable-background-networking", "--disable-component-update", "--disable-sync",
               "--hide-scrollbars", f"--user-data-dir={scratch}", f"--screenshot={out}",
               f"--window-size={size[0]},{size[1]}", page.resolve().as_uri()]
    result = subprocess.run(command, capture_output=True, text=True, timeout=60)
    assert out.exists(), f"chromium wrote no screenshot: {result.stderr[-500:]}"
    return sitk.GetArrayFromImage(sitk.ReadImage(str(out)))[..., :3]


@pytest.mark.skipif(CHROMIUM is None, reason="Chromium is not installed (Debian: apt-get install chromium)")
def test_chromium_draws_the_embedded_renderings(demo_report, tmp_path):
    from fracture_reduction.widgets.plan_view import fragment_colors
    from fracture_reduction.widgets.report import write_report
    from fracture_reduction.widgets.scene import PLAN_COLOR
    folder, images = demo_report
    red = fragment_colors([1, 11, 21, 22])[21]
    with_images = screenshot(write_report(folder / "report.json", images, tmp_path / "with.html"),
                             tmp_path / "with.png", tmp_path / "profile")
    without = screenshot(write_report(folder / "report.json", {}, tmp_path / "without.html"),
                         tmp_path / "without.png", tmp_path / "profile")
    # the renderings' colours (fragment 21 red, plan green, in both images) appear only when embedded
    for color, least in ((red, 2000), (PLAN_COLOR, 1000)):
        assert color_mask(with_images, color).sum() > least, f"{color} not drawn"
        assert color_mask(without, color).sum() < 50
    # and they are drawn at their size: the red pixels span most of a 420 px wide figure's fragment
    rows = np.flatnonzero(color_mask(with_images, red).any(1))
    assert rows.size > 40
