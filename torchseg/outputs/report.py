"""The HTML report of a run: one self-contained page, plots drawn as inline SVG.

The page links the run's pictures by relative path (render.png, animation.gif,
overlays/<camera>.png) and needs nothing from the network: styles are inline and the
plots are SVG written by ``svg_line_plot``. Colours follow ``render.segment_colour``,
so segment k has the same colour in the plots as in the pictures.
"""

from __future__ import annotations

import html
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from ..errors import ShapeError, check_shape
from ..motion import RigidMotion, rotation_angle
from .render import AMBIGUOUS_COLOUR, segment_colour

#: Average width of a legend character (12 px sans-serif) used to lay out plot keys.
LEGEND_CHAR_PX = 7
HISTORY_COLUMNS = ("frame", "ambiguous_voxels", "unassigned_voxels", "segments", "seconds")
#: Colour of the unassigned-voxel curve (the unassigned label's own near-white would not show on white).
UNASSIGNED_CURVE_COLOUR = "#c9a227"


@dataclass(frozen=True)
class ReportConfig:
    """Layout of report.html."""

    title: str = "torchseg run"
    """page heading (the scene name is a good choice)"""
    plot_width: int = 560
    """width of each SVG plot in CSS pixels"""
    plot_height: int = 280
    """height of each SVG plot in CSS pixels"""


def write_report(
    path: str | Path,
    *,
    summary: Mapping[str, object],
    history: Sequence[Mapping[str, float]],
    motions: RigidMotion,
    segment_ids: Sequence[int] | torch.Tensor,
    timings: Mapping[str, float],
    images: Mapping[str, str],
    joints: Mapping | None = None,
    accuracy: Mapping | None = None,
    names: Mapping[int, str] | None = None,
    centroids: torch.Tensor | None = None,
    config: ReportConfig | None = None,
    warnings: Sequence[str] = (),
    confidence: torch.Tensor | None = None,
    flagged: torch.Tensor | None = None,
    replaced: torch.Tensor | None = None,
    frame_numbers: Sequence[int] | None = None,
    undetermined: torch.Tensor | None = None,
) -> Path:
    """Write the run's report.html at ``path`` (one self-contained page); returns ``path``.

    summary: headline numbers {name: value}; history: history.csv rows (``frame,
    ambiguous_voxels, unassigned_voxels, segments, seconds``) in the order the frames were
    folded in; motions: RigidMotion (S, F) frame_k_from_ref, row s for ``segment_ids[s]``;
    timings: {stage: seconds}; images: {caption: path relative to the report} (a ``.gif``
    is shown as the animation, paths under ``overlays/`` as the camera gallery); joints:
    joints.json content; accuracy: optional ground-truth scores {name: number or dict};
    names: {segment id: name}; centroids: (S, 3) segment centroids at the reference frame,
    which the translation plot follows (else the world origin is followed); warnings: the
    faults the run met and worked around (``RunResult.warnings``), listed under the summary;
    confidence (S, F) in [0, 1], flagged (S, F) bool and replaced (S, F) bool: the motion check's
    verdict on every motion (``motion_check``), plotted per frame with the flagged frames listed;
    frame_numbers (F,): the capture's number of each frame (default 0..F-1); undetermined (S, F) bool:
    the motions the evidence does not tell from a turn of a few degrees, counted per segment.
    """
    config = config or ReportConfig()
    ids = [int(v) for v in (segment_ids.tolist() if isinstance(segment_ids, torch.Tensor) else segment_ids)]
    check_shape("motions", motions.t, (len(ids), None, 3))
    F = motions.t.shape[1]
    for name, value in (("confidence", confidence), ("flagged", flagged), ("replaced", replaced),
                        ("undetermined", undetermined)):
        if value is not None:
            check_shape(name, value, (len(ids), F))
    if centroids is not None:
        check_shape("centroids", centroids, (len(ids), 3))
    for i, row in enumerate(history):
        missing = [k for k in HISTORY_COLUMNS if k not in row]
        if missing:
            raise ShapeError(f"history: expected columns {HISTORY_COLUMNS} in every row, row {i} lacks {missing}")
    names = dict(names or {})
    w, h = config.plot_width, config.plot_height

    sections = [
        _summary_section(summary),
        _warnings_section(warnings),
        _pictures_section(images),
        _section("Ambiguous region over the sequence", _history_plot(history, w, h) + _history_table(history),
                 "Voxels claimed by two or more segments (ambiguous) and by none (unassigned) after each frame "
                 "is folded into the segmentation. The ambiguous region near the joints shrinks as frames "
                 "with more motion are added."),
        _section("Motion of each segment", _motion_plots(motions, ids, names, centroids, w, h),
                 "Rigid motion of each segment from the reference frame to every frame: rotation angle, "
                 "and the distance moved by " + ("the segment's centroid." if centroids is not None
                                                  else "the world origin under the segment's motion.")),
        _confidence_section(confidence, flagged, replaced, ids, names, frame_numbers, w, h, undetermined),
        _joints_section(joints, names),
        _section("Time per stage", _timings_table(timings)),
    ]
    if accuracy:
        sections.append(_section("Accuracy against ground truth", _value_table(accuracy)))
    sections.append(_overlays_section(images))
    body = "\n".join(s for s in sections if s)
    page = (
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
        f"<title>{_e(config.title)}</title>\n<style>{_CSS}</style>\n</head>\n<body>\n"
        f"<header><h1>{_e(config.title)}</h1></header>\n<main>\n{body}\n</main>\n</body>\n</html>\n"
    )
    path = Path(path)
    path.write_text(page, encoding="utf-8")
    return path


# SVG plots -----------------------------------------------------------------------------

def svg_line_plot(
    series: Sequence[Mapping],
    *,
    title: str,
    x_label: str,
    y_label: str,
    width: int = 560,
    height: int = 280,
    x_ticks: Sequence[tuple[float, str]] | None = None,
) -> str:
    """An inline SVG line plot.

    series: dicts {"name", "x": (n,), "y": (n,), "colour", "dash": bool (optional)};
    non-finite y values break the line. x_ticks: (position, text) pairs, else ticks are
    chosen at round numbers. The y axis starts at 0 when every value is non-negative. A
    key of more than one row makes the plot taller than ``height``.
    """
    left, right, bottom = 64, 16, 46
    legend_rows = _legend_layout(series, width - left - right)
    rows = max(r for r, _ in legend_rows) + 1 if legend_rows else 0
    top = 30 + 16 * rows
    height += 16 * max(rows - 1, 0)  # a long key adds height instead of squeezing the plot
    pw, ph = width - left - right, height - top - bottom
    xs = [float(x) for s in series for x in s["x"]]
    ys = [float(y) for s in series for y in s["y"] if math.isfinite(float(y))]
    x0, x1 = (min(xs), max(xs)) if xs else (0.0, 1.0)
    if x_ticks:
        x0, x1 = min(x0, *(p for p, _ in x_ticks)), max(x1, *(p for p, _ in x_ticks))
    y0, y1 = (min(ys), max(ys)) if ys else (0.0, 1.0)
    if y0 >= 0:
        y0 = 0.0
    if x1 == x0:
        x0, x1 = x0 - 0.5, x1 + 0.5
    y_step = _nice_step(y1 - y0 if y1 > y0 else max(abs(y1), 1.0))
    y0 = math.floor(y0 / y_step) * y_step
    y1 = max(math.ceil(y1 / y_step) * y_step, y0 + y_step)

    def px(x):
        return left + (x - x0) / (x1 - x0) * pw

    def py(y):
        return top + ph - (y - y0) / (y1 - y0) * ph

    out = [f'<svg class="plot" width="{width}" height="{height}" '
           f'viewBox="0 0 {width} {height}" role="img" aria-label="{_e(title)}">',
           f'<title>{_e(title)}</title>',
           f'<text x="{left}" y="20" class="plot-title">{_e(title)}</text>']
    n_y = int(round((y1 - y0) / y_step))
    for i in range(n_y + 1):
        y = y0 + i * y_step
        out.append(f'<line x1="{left}" x2="{left + pw}" y1="{py(y):.1f}" y2="{py(y):.1f}" class="grid"/>')
        out.append(f'<text x="{left - 6}" y="{py(y) + 4:.1f}" class="tick" text-anchor="end">'
                   f'{_fmt_tick(y, y_step)}</text>')
    ticks = list(x_ticks) if x_ticks else _round_ticks(x0, x1)
    for x, text in ticks:
        out.append(f'<line x1="{px(x):.1f}" x2="{px(x):.1f}" y1="{top + ph}" y2="{top + ph + 4}" class="axis"/>')
        out.append(f'<text x="{px(x):.1f}" y="{top + ph + 17}" class="tick" text-anchor="middle">{_e(text)}</text>')
    out.append(f'<polyline points="{left},{top} {left},{top + ph} {left + pw},{top + ph}" class="axis" '
               f'fill="none"/>')
    out.append(f'<text x="{left + pw / 2:.1f}" y="{height - 8}" class="label" text-anchor="middle">'
               f'{_e(x_label)}</text>')
    out.append(f'<text transform="translate(14 {top + ph / 2:.1f}) rotate(-90)" class="label" '
               f'text-anchor="middle">{_e(y_label)}</text>')
    for s in series:
        colour = _e(s["colour"])
        dash = ' stroke-dasharray="6 4"' if s.get("dash") else ""
        runs, run = [], []
        for x, y in zip(s["x"], s["y"], strict=True):
            if math.isfinite(float(y)):
                run.append((float(x), float(y)))
            elif run:
                runs.append(run)
                run = []
        if run:
            runs.append(run)
        for run in runs:
            pts = " ".join(f"{px(x):.1f},{py(y):.1f}" for x, y in run)
            out.append(f'<polyline points="{pts}" fill="none" stroke="{colour}" stroke-width="2.2"{dash}/>')
            for x, y in run:
                out.append(f'<circle cx="{px(x):.1f}" cy="{py(y):.1f}" r="3" fill="{colour}">'
                           f'<title>{_e(s["name"])}: {_fmt_value(y)} at {_fmt_value(x)}</title></circle>')
    for s, (row, x) in zip(series, legend_rows, strict=True):  # the key, in rows under the title
        y = 34 + 16 * row
        dash = ' stroke-dasharray="6 4"' if s.get("dash") else ""
        out.append(f'<line x1="{left + x}" x2="{left + x + 20}" y1="{y - 4}" y2="{y - 4}" '
                   f'stroke="{_e(s["colour"])}" stroke-width="2.5"{dash}/>')
        out.append(f'<text x="{left + x + 25}" y="{y}" class="legend">{_e(s["name"])}</text>')
    out.append("</svg>")
    return "\n".join(out)


def _legend_layout(series, width: float) -> list[tuple[int, float]]:
    """(row, x offset) of each series' key entry: left to right, wrapping at ``width``."""
    rows, row, x = [], 0, 0.0
    for s in series:
        size = 25 + LEGEND_CHAR_PX * len(str(s["name"])) + 14
        if x > 0 and x + size > width:
            row, x = row + 1, 0.0
        rows.append((row, x))
        x += size
    return rows


def _nice_step(span: float, target: int = 5) -> float:
    """A round tick step (1, 2 or 5 times a power of ten) giving about ``target`` ticks over ``span``."""
    raw = span / target
    power = 10 ** math.floor(math.log10(raw))
    for m in (1, 2, 5, 10):
        if m * power >= raw:
            return m * power
    return 10 * power


def _round_ticks(x0: float, x1: float) -> list[tuple[float, str]]:
    step = _nice_step(x1 - x0)
    first = math.ceil(x0 / step - 1e-9) * step
    n = int(math.floor((x1 - first) / step + 1e-9))
    return [(first + i * step, _fmt_tick(first + i * step, step)) for i in range(n + 1)]


def _fmt_tick(v: float, step: float) -> str:
    digits = max(0, -int(math.floor(math.log10(step)))) if step < 1 else 0
    return f"{v:.{digits}f}"


# sections ------------------------------------------------------------------------------

def _section(title: str, content: str, note: str | None = None) -> str:
    intro = f'<p class="note">{_e(note)}</p>\n' if note else ""
    return f"<section>\n<h2>{_e(title)}</h2>\n{intro}{content}\n</section>"


def _summary_section(summary: Mapping[str, object]) -> str:
    cards = "\n".join(
        f'<div class="card"><div class="value">{_e(_fmt_value(v))}</div><div class="key">{_e(_humanise(k))}</div></div>'
        for k, v in summary.items()
    )
    return _section("Summary", f'<div class="cards">\n{cards}\n</div>')


def _warnings_section(warnings: Sequence[str]) -> str:
    if not warnings:
        return ""
    items = "\n".join(f"<li>{_e(w)}</li>" for w in warnings)
    return _section("Warnings", f"<ul>\n{items}\n</ul>",
                    "Faults in the input that the run worked around; the results they touch deserve a check.")


def _pictures_section(images: Mapping[str, str]) -> str:
    figures = [
        f'<figure><img src="{_e(p)}" alt="{_e(k)}"><figcaption>{_e(k)}</figcaption></figure>'
        for k, p in images.items() if not _is_overlay(p)
    ]
    if not figures:
        return ""
    return _section("Segmentation and motion", '<div class="pictures">\n' + "\n".join(figures) + "\n</div>",
                    "Left: the voxels of the reference frame coloured by segment (grey: claimed by several "
                    "segments, light: by none). Right: the segment surfaces moved by their estimated motions "
                    "through the frames, with the joints.")


def _overlays_section(images: Mapping[str, str]) -> str:
    figures = [
        f'<figure class="small"><img src="{_e(p)}" alt="{_e(k)}"><figcaption>{_e(k)}</figcaption></figure>'
        for k, p in images.items() if _is_overlay(p)
    ]
    if not figures:
        return ""
    return _section("Labels seen by each camera", '<div class="gallery">\n' + "\n".join(figures) + "\n</div>",
                    "The reference-frame silhouette of each camera (grey, outlined) with the segment labels "
                    "projected onto it, the front-most voxel colouring each pixel.")


def _is_overlay(path: str) -> bool:
    return Path(path).parts[:1] == ("overlays",)


def _history_plot(history, w, h) -> str:
    if not history:
        return '<p class="empty">No frame was folded in.</p>'
    x = list(range(1, len(history) + 1))
    series = [
        {"name": "ambiguous", "x": x, "y": [float(r["ambiguous_voxels"]) for r in history],
         "colour": AMBIGUOUS_COLOUR},
        {"name": "unassigned", "x": x, "y": [float(r["unassigned_voxels"]) for r in history],
         "colour": UNASSIGNED_CURVE_COLOUR, "dash": True},
    ]
    step = max(1, len(history) // 12)
    ticks = [(i + 1, f"t{int(r['frame'])}") for i, r in enumerate(history) if i % step == 0 or i == len(history) - 1]
    return '<div class="plots">' + svg_line_plot(
        series, title="Ambiguous and unassigned voxels", x_label="frame folded in (in order of use)",
        y_label="voxels", width=w, height=h, x_ticks=ticks) + "</div>"


def _history_table(history) -> str:
    if not history:
        return ""
    head = "<tr><th>order</th><th>frame</th><th>ambiguous voxels</th><th>unassigned voxels</th><th>segments</th>" \
           "<th>seconds</th></tr>"
    rows = [
        f"<tr><td>{i + 1}</td><td>{int(r['frame'])}</td><td>{_fmt_value(r['ambiguous_voxels'])}</td>"
        f"<td>{_fmt_value(r['unassigned_voxels'])}</td><td>{_fmt_value(r['segments'])}</td>"
        f"<td>{float(r['seconds']):.3f}</td></tr>"
        for i, r in enumerate(history)
    ]
    table = f'<table class="numbers history">{head}{"".join(rows)}</table>'
    return f"<details><summary>history.csv</summary>{table}</details>"


def _motion_plots(motions: RigidMotion, ids, names, centroids, w, h) -> str:
    F = motions.t.shape[1]
    if not ids or F == 0:
        return '<p class="empty">No segment.</p>'
    angle = torch.rad2deg(rotation_angle(motions.R.double()))  # (S, F)
    if centroids is None:
        moved = motions.t.double().norm(dim=-1)
    else:
        c = centroids.to(motions.t.device, torch.float64)[:, None, None, :]  # (S, 1, 1, 3)
        m = RigidMotion(motions.R.double(), motions.t.double())
        moved = (m.apply(c).squeeze(-2) - c.squeeze(-2)).norm(dim=-1)  # (S, F)
    moved_mm = (1000 * moved).tolist()
    angle = angle.tolist()
    frames = list(range(F))
    ticks = None if F > 15 else [(f, str(f)) for f in frames]
    rot = [{"name": _segment_name(v, names), "x": frames, "y": angle[s], "colour": segment_colour(v)}
           for s, v in enumerate(ids)]
    trans = [{"name": _segment_name(v, names), "x": frames, "y": moved_mm[s], "colour": segment_colour(v)}
             for s, v in enumerate(ids)]
    what = "centroid displacement" if centroids is not None else "translation |t|"
    return '<div class="plots">' + svg_line_plot(
        rot, title="Rotation from the reference frame", x_label="frame", y_label="degrees",
        width=w, height=h, x_ticks=ticks) + svg_line_plot(
        trans, title=f"{what[0].upper()}{what[1:]} from the reference frame", x_label="frame", y_label="mm",
        width=w, height=h, x_ticks=ticks) + "</div>"


def _confidence_section(confidence, flagged, replaced, ids, names, frame_numbers, w, h, undetermined=None) -> str:
    if confidence is None or not ids:
        return ""
    F = confidence.shape[1]
    number = list(frame_numbers) if frame_numbers is not None else list(range(F))
    frames = list(range(F))
    ticks = None if F > 15 else [(f, str(number[f])) for f in frames]
    series = [{"name": _segment_name(v, names), "x": frames, "y": confidence[s].double().tolist(),
               "colour": segment_colour(v)} for s, v in enumerate(ids)]
    plot = '<div class="plots">' + svg_line_plot(series, title="Confidence of each motion", x_label="frame",
                                                 y_label="confidence", width=w, height=h, x_ticks=ticks) + "</div>"
    rows = []
    if flagged is not None:
        for s, v in enumerate(ids):
            for f in flagged[s].nonzero()[:, 0].tolist():
                done = "replaced" if replaced is not None and bool(replaced[s, f]) else "kept (no better estimate)"
                rows.append(f"<tr><td>{_swatch(v)}{_e(_segment_name(v, names))}</td><td>{number[f]}</td>"
                            f"<td>{float(confidence[s, f]):.2f}</td><td>{done}</td></tr>")
    if rows:
        table = ('<table class="numbers"><tr><th>segment</th><th>frame</th><th>confidence</th><th>motion</th></tr>'
                 + "".join(rows) + "</table>")
    else:
        table = '<p class="empty">No motion was flagged.</p>'
    if undetermined is not None and bool(undetermined.any()):
        counts = [(v, undetermined[s].nonzero()[:, 0].tolist()) for s, v in enumerate(ids)]
        table += ('<table class="numbers"><tr><th>segment</th><th>undetermined frames</th></tr>'
                  + "".join(f"<tr><td>{_swatch(v)}{_e(_segment_name(v, names))}</td>"
                            f"<td>{len(fs)}: {', '.join(str(number[f]) for f in fs)}</td></tr>"
                            for v, fs in counts if fs) + "</table>")
    return _section("Motion confidence", plot + table,
                    "How well the hulls, the tracked points and the neighbouring frames support each segment's "
                    "motion in each frame (1: as well as the segment's other frames). A flagged motion is replaced "
                    "by the best supported of the interpolation between its unflagged neighbours, their motions and "
                    "the original; the confidence shown is the one of the motion kept. An undetermined motion is "
                    "one the evidence does not tell from the same motion turned a few degrees "
                    "(motion_check.undetermined_deg): its rotation is known no better than that.")


def _joints_section(joints, names) -> str:
    if not joints or not joints.get("joints"):
        return _section("Joints", '<p class="empty">No joint was found.</p>')
    root = joints.get("root")
    head = ("<tr><th>parent</th><th>child</th><th>type</th><th>centre x, y, z (m)</th><th>axis</th>"
            "<th>residual (mm)</th></tr>")
    rows = []
    for j in joints["joints"]:
        centre = ", ".join(f"{float(v):.3f}" for v in j["center"])
        axis = "—" if j.get("axis") is None else ", ".join(f"{float(v):.2f}" for v in j["axis"])
        residual = j.get("residual_mm")
        residual = "—" if residual is None else f"{float(residual):.2f}"
        rows.append(
            f"<tr><td>{_swatch(j['parent'])}{_e(_segment_name(j['parent'], names))}</td>"
            f"<td>{_swatch(j['child'])}{_e(_segment_name(j['child'], names))}</td><td>{_e(str(j['type']))}</td>"
            f"<td class=\"num\">{centre}</td><td class=\"num\">{axis}</td><td class=\"num\">{residual}</td></tr>"
        )
    note = None if root is None else f"Kinematic tree rooted at {_segment_name(root, names)}."
    return _section("Joints", f'<table class="joints">{head}{"".join(rows)}</table>', note)


def _timings_table(timings: Mapping[str, float]) -> str:
    if not timings:
        return '<p class="empty">No timing was recorded.</p>'
    total = sum(float(v) for v in timings.values())
    head = "<tr><th>stage</th><th>seconds</th><th>share</th></tr>"
    rows = []
    for stage, seconds in timings.items():
        share = float(seconds) / total if total > 0 else 0.0
        rows.append(
            f"<tr><td>{_e(_humanise(stage))}</td><td class=\"num\">{float(seconds):.3f}</td>"
            f'<td class="bar"><span style="width:{75 * share:.1f}%"></span>{100 * share:.0f}%</td></tr>'
        )
    rows.append(f'<tr class="total"><td>total</td><td class="num">{total:.3f}</td><td></td></tr>')
    return f'<table class="timings">{head}{"".join(rows)}</table>'


def _value_table(values: Mapping) -> str:
    rows = []
    for k, v in values.items():
        cell = _value_table(v) if isinstance(v, Mapping) else _e(_fmt_value(v))
        rows.append(f"<tr><th>{_e(_humanise(str(k)))}</th><td>{cell}</td></tr>")
    return f'<table class="values">{"".join(rows)}</table>'


# formatting ----------------------------------------------------------------------------

def _e(text) -> str:
    return html.escape(str(text), quote=True)


def _humanise(key: str) -> str:
    return str(key).replace("_", " ")


def _fmt_value(v) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, torch.Tensor) and v.numel() == 1:
        v = v.item()
    if isinstance(v, int):
        return f"{v:,}"
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        if v == int(v) and abs(v) < 1e15:
            return f"{int(v):,}"
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return ", ".join(_fmt_value(x) for x in v)
    return str(v)


def _segment_name(v, names) -> str:
    name = names.get(int(v))
    return f"{int(v)} {name}" if name else f"segment {int(v)}"


def _swatch(v) -> str:
    return f'<span class="swatch" style="background:{segment_colour(int(v))}"></span>'


_CSS = """
:root { --ink: #1f2328; --muted: #59636e; --line: #d8dee4; --panel: #f6f8fa; }
* { box-sizing: border-box; }
body { margin: 0; font: 15px/1.5 system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; color: var(--ink);
       background: #ffffff; }
header { padding: 18px 32px; border-bottom: 1px solid var(--line); background: var(--panel); }
h1 { margin: 0; font-size: 24px; font-weight: 600; }
main { max-width: 1400px; margin: 0 auto; padding: 8px 32px 48px; }
section { margin-top: 28px; }
h2 { font-size: 18px; font-weight: 600; margin: 0 0 6px; padding-bottom: 4px; border-bottom: 1px solid var(--line); }
p.note { color: var(--muted); margin: 4px 0 12px; max-width: 900px; }
p.empty { color: var(--muted); font-style: italic; }
.cards { display: flex; flex-wrap: wrap; gap: 12px; }
.card { background: var(--panel); border: 1px solid var(--line); border-radius: 8px; padding: 10px 16px;
        min-width: 150px; }
.card .value { font-size: 22px; font-weight: 600; font-variant-numeric: tabular-nums; }
.card .key { color: var(--muted); font-size: 13px; }
.pictures { display: flex; flex-wrap: wrap; gap: 16px; align-items: flex-start; }
.gallery { display: flex; flex-wrap: wrap; gap: 16px; align-items: flex-start; }
figure { margin: 0; border: 1px solid var(--line); border-radius: 8px; padding: 8px; background: #fff; }
figure img { display: block; max-width: 100%; height: auto; }
figure.small img { width: 320px; }
figcaption { color: var(--muted); font-size: 13px; margin-top: 4px; text-align: center; }
.plots { display: flex; flex-wrap: wrap; gap: 16px; }
svg.plot { border: 1px solid var(--line); border-radius: 8px; background: #fff; }
svg .grid { stroke: #eaeef2; stroke-width: 1; }
svg .axis { stroke: #8c959f; stroke-width: 1; }
svg .tick { font-size: 11px; fill: var(--muted); }
svg .label { font-size: 12px; fill: var(--ink); }
svg .legend { font-size: 12px; fill: var(--ink); }
svg .plot-title { font-size: 13px; font-weight: 600; fill: var(--ink); }
table { border-collapse: collapse; margin: 6px 0; font-variant-numeric: tabular-nums; }
th, td { border-bottom: 1px solid var(--line); padding: 4px 12px; text-align: left; vertical-align: top; }
th { background: var(--panel); font-weight: 600; }
td.num { text-align: right; font-family: ui-monospace, SFMono-Regular, Menlo, monospace; font-size: 13px; }
table.history td { text-align: right; }
table.values table { margin: 0; }
tr.total td { font-weight: 600; border-top: 2px solid var(--line); }
td.bar { min-width: 180px; color: var(--muted); font-size: 12px; }
td.bar span { display: inline-block; height: 10px; background: #4e79a7; border-radius: 2px; margin-right: 6px; }
.swatch { display: inline-block; width: 11px; height: 11px; border-radius: 2px; margin-right: 6px;
          border: 1px solid #404040; vertical-align: -1px; }
details summary { cursor: pointer; color: var(--muted); margin: 8px 0; }
"""
