"""The HTML case report: one self-contained file (images embedded as base64 PNG, inline CSS).

Input is a ``report.json`` (path or dict) with any of the sections ``case`` {subject, category, seed},
``segmentation`` {method, seconds, fragments [{label, dice, hausdorff_mm}]}, ``planning`` {method,
seconds, fragments [{label, bone, translation_mm [3], rotation_deg [3], error_translation_mm,
error_rotation_deg}]}, ``registration`` {seconds, fragments [{label, error_translation_mm,
error_rotation_deg, error_in_plane_mm, error_out_of_plane_mm, reliable}]} and ``guidance`` {seconds,
fragments [{label, translation_mm [3], rotation_deg [3]}]}; absent sections and columns are left out.
A section's ``warnings`` [str] (what the stage reported: a fragment it could not plan, a registration
it does not trust) are listed under its table.
Motions in anatomical terms: translation of the fragment centroid along left-right (+ toward the
patient's left), anterior-posterior (+ posterior), superior-inferior (+ superior), rotation (deg) about
those axes (right-hand rule).
"""

from __future__ import annotations

import base64
import html
from pathlib import Path

from fracture_reduction import __version__
from fracture_reduction.logic import io
from fracture_reduction.logic.errors import InputError

AXES = ("LR", "AP", "SI")
MOTION_COLUMNS = ([(f"translation_mm.{k}", f"{a} mm") for k, a in enumerate(AXES)]
                  + [(f"rotation_deg.{k}", f"rot {a} deg") for k, a in enumerate(AXES)])
SEGMENTATION_COLUMNS = [("label", "fragment"), ("dice", "Dice"), ("hausdorff_mm", "Hausdorff mm")]
PLANNING_COLUMNS = ([("label", "fragment"), ("bone", "bone")] + MOTION_COLUMNS
                    + [("error_translation_mm", "error mm"), ("error_rotation_deg", "error deg")])
REGISTRATION_COLUMNS = [("label", "fragment"), ("error_translation_mm", "error mm"),
                        ("error_rotation_deg", "error deg"), ("error_in_plane_mm", "in-plane mm"),
                        ("error_out_of_plane_mm", "out-of-plane mm"), ("reliable", "reliable")]
GUIDANCE_COLUMNS = [("label", "fragment")] + MOTION_COLUMNS

STYLE = """
body { font-family: sans-serif; margin: 24px; color: #222; max-width: 1400px; }
h1 { font-size: 22px; } h2 { font-size: 18px; border-bottom: 1px solid #ccc; padding-bottom: 4px; }
table { border-collapse: collapse; margin: 8px 0 16px; }
th, td { border: 1px solid #bbb; padding: 4px 10px; text-align: right; }
th { background: #eee; } td:first-child, th:first-child, td.text { text-align: left; }
.figures { display: flex; flex-wrap: wrap; gap: 12px; }
.warnings { color: #a04000; }
figure { margin: 0; } figure img { width: 420px; border: 1px solid #ccc; }
figcaption { font-size: 13px; text-align: center; }
.note { font-size: 13px; color: #555; }
"""


def _value(record: dict, key: str):
    """``record[key]``, where ``key`` may be ``name.index`` into a list."""
    name, _, index = key.partition(".")
    value = record.get(name)
    if index and isinstance(value, (list, tuple)):
        value = value[int(index)] if int(index) < len(value) else None
    return value


def _format(value) -> str:
    if value is None:
        return "&ndash;"
    if isinstance(value, bool):
        return "yes" if value else "<b>no</b>"
    if isinstance(value, float):
        return f"{value:.2f}" if round(value, 2) != 0 else "0.00"  # no "-0.00"
    return html.escape(str(value))


def _cell(value) -> str:
    """A table cell: numbers right-aligned (the style's default), text left-aligned."""
    text = isinstance(value, str) and not value.replace(".", "", 1).lstrip("-").isdigit()
    return f'<td class="text">{_format(value)}</td>' if text else f"<td>{_format(value)}</td>"


def table(rows: list[dict], columns: list[tuple[str, str]]) -> str:
    """An HTML table of ``rows`` with the ``(key, heading)`` columns that any row has a value for."""
    shown = [(key, heading) for key, heading in columns if any(_value(r, key) is not None for r in rows)]
    if not rows or not shown:
        return '<p class="note">no entries</p>'
    head = "".join(f"<th>{html.escape(heading)}</th>" for _, heading in shown)
    body = "".join("<tr>" + "".join(_cell(_value(r, key)) for key, _ in shown) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _seconds(section: dict):
    """A section's wall-clock seconds: a number, or the total of a per-stage dict."""
    seconds = section.get("seconds")
    if isinstance(seconds, dict):
        return seconds.get("total", sum(v for v in seconds.values() if isinstance(v, (int, float))))
    return seconds


def _image_tag(path: Path) -> str:
    data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
    return f'<img src="data:image/png;base64,{data}" alt="{html.escape(Path(path).name)}">'


def merge_plan_terms(report: dict, plan: dict) -> dict:
    """``report`` with each planning fragment completed by the plan.json fragment of the same label
    (its bone, translation_mm and rotation_deg where the report has none), adding a planning section
    if there is none."""
    planning = dict(report.get("planning") or {"method": plan.get("method"), "seconds": plan.get("seconds")})
    by_label = {int(f["label"]): f for f in plan.get("fragments", [])}
    rows = planning.get("fragments") or [{"label": label} for label in sorted(by_label)]
    merged = []
    for row in rows:
        source = by_label.get(int(row["label"]), {})
        filled = {k: v for k, v in row.items() if v not in (None, "")}
        merged.append({**{k: source[k] for k in ("bone", "translation_mm", "rotation_deg") if k in source}, **filled})
    planning["fragments"] = merged
    return {**report, "planning": planning}


def _load(report) -> dict:
    data = io.read_json(report) if isinstance(report, (str, Path)) else report
    if not isinstance(data, dict):
        raise InputError(f"{report}: a report must be a JSON object")
    return data


def report_html(report: dict, images: dict[str, Path]) -> str:
    """The report page as a string (see module doc)."""
    case = report.get("case", {})
    heading = ", ".join(f"{k} {_format(case[k])}" for k in ("subject", "category", "seed") if k in case)
    parts = [f"<h1>Pelvic fracture reduction: {heading or 'case report'}</h1>",
             f'<p class="note">fracture-reduction {__version__}. LPS millimetres; translations of the '
             "fragment centroid along left-right (+ toward the patient's left), anterior-posterior "
             "(+ posterior) and superior-inferior (+ superior); rotations in degrees about those axes.</p>",
             "<h2>Inputs</h2>",
             table([{"item": k, "value": v} for k, v in case.items()], [("item", "item"), ("value", "value")])]
    sections = [("segmentation", "Segmentation", SEGMENTATION_COLUMNS),
                ("planning", "Reduction plan", PLANNING_COLUMNS),
                ("registration", "3D-2D registration", REGISTRATION_COLUMNS),
                ("guidance", "Guidance (motion still to apply, intraoperative)", GUIDANCE_COLUMNS)]
    timings = []
    for key, title, columns in sections:
        section = report.get(key)
        if not section:
            continue
        method = f" ({html.escape(str(section['method']))})" if section.get("method") else ""
        parts += [f"<h2>{title}{method}</h2>", table(section.get("fragments", []), columns)]
        if section.get("warnings"):
            items = "".join(f"<li>{html.escape(str(w))}</li>" for w in section["warnings"])
            parts.append(f'<ul class="warnings">{items}</ul>')
        timings.append({"stage": key, "seconds": _seconds(section)})
    parts += ["<h2>Timings</h2>", table(timings, [("stage", "stage"), ("seconds", "seconds")])]
    if images:
        figures = "".join(f"<figure>{_image_tag(path)}<figcaption>{html.escape(name)}</figcaption></figure>"
                          for name, path in images.items())
        parts += ["<h2>Renderings</h2>", f'<div class="figures">{figures}</div>']
    return ("<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>Fracture reduction report</title>"
            f"<style>{STYLE}</style></head><body>{''.join(parts)}</body></html>\n")


def write_report(report, images: dict[str, Path], out_path, overwrite: bool = False) -> Path:
    """Write the self-contained HTML report of ``report`` (report.json path or dict) with ``images``
    (caption -> PNG path) embedded; atomic. Returns ``out_path``."""
    data = _load(report)
    for name, path in images.items():
        if not Path(path).is_file():
            raise InputError(f"{path}: image '{name}' for the report does not exist")
    return io.write_text(out_path, report_html(data, images), overwrite)
