"""The calibration report as one HTML page: the numbers as tables, the plots as PNGs.

``images="inline"`` embeds every PNG as a base64 ``data:`` URI (one self-contained file: what
the server answers); ``images="files"`` refers to ``<key>.png`` files written beside
``index.html`` (:func:`write_report`, the CLI's ``--report DIR``). No script, no external
resource: the page works offline.

The served page has two parts. Everything drawn from the version's own files (immutable once
published) is :class:`VersionPage`, rendered once and cached by the server; the *live* part —
the active badge and the list of versions, which change with every activation, rollback or
refit — is :func:`live_html`, rendered on every request into the page's :data:`LIVE_SLOT`.
"""

from __future__ import annotations

import base64
import html
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from app.reports.content import VersionContent, as_dict
from app.reports.plots import Plot, render_plots

ImageMode = Literal["inline", "files"]

_CSS = """
body{font:14px/1.45 system-ui,-apple-system,"Segoe UI",Roboto,"DejaVu Sans",sans-serif;
 margin:0;color:#1d2329;background:#f5f6f8}
header{background:#1d2329;color:#fff;padding:14px 24px}
header h1{margin:0;font-size:20px}header p{margin:4px 0 0;color:#c9d1d9}
header a{color:#8cc4ff}
main{padding:16px 24px;max-width:1760px}
section{background:#fff;border:1px solid #dde1e6;border-radius:6px;padding:12px 16px;
 margin:0 0 16px}
h2{font-size:16px;margin:0 0 8px}
table{border-collapse:collapse;margin:4px 0 8px;font-variant-numeric:tabular-nums}
th,td{border:1px solid #dde1e6;padding:3px 8px;text-align:right;white-space:nowrap}
th{background:#eef1f4}td.l,th.l{text-align:left}td.l{white-space:normal;max-width:560px}
.grid{display:grid;grid-template-columns:repeat(auto-fill,minmax(620px,1fr));gap:16px}
figure{margin:0;background:#fff;border:1px solid #dde1e6;border-radius:6px;padding:8px}
figure img{width:100%;height:auto;display:block}
figcaption{font-size:12.5px;color:#4a545e;margin-top:6px}
.missing{border:1px dashed #b0b8c1;border-radius:4px;padding:36px 16px;color:#6a737d;
 text-align:center;background:#fafbfc}
.swatch{display:inline-block;width:11px;height:11px;border:1px solid #333;margin-right:5px;
 vertical-align:-1px}
pre{background:#f6f8fa;padding:8px;overflow:auto;max-height:480px;font-size:12px}
.note{color:#4a545e;font-size:12.5px}
.badge{display:inline-block;border-radius:4px;padding:1px 8px;font-size:12.5px;
 background:#57606a;color:#fff}.badge.active{background:#1a7f37}
"""

#: Where the live part (:func:`live_html`) goes in a :class:`VersionPage`.
LIVE_SLOT = "<!--lidarseg:live-->"


def _e(v: Any) -> str:
    return html.escape(str(v), quote=True)


def fmt(v: Any, digits: int = 2) -> str:
    """How the page prints a number: ``digits`` decimals, thousands separators, '–' for none."""
    if v is None or isinstance(v, bool):
        return "–" if v is None else ("yes" if v else "no")
    if isinstance(v, int):
        return f"{v:,}"
    if isinstance(v, float):
        return "–" if not math.isfinite(v) else f"{v:,.{digits}f}"
    return _e(v)


def _table(head: Sequence[str], rows: Sequence[Sequence[str]], left: int = 1) -> str:
    """An HTML table; cells are already-escaped strings; the first ``left`` columns align left."""
    th = "".join((f'<th class="l">{h}</th>' if i < left else f"<th>{h}</th>")
                 for i, h in enumerate(head))
    body = "".join(
        "<tr>" + "".join((f'<td class="l">{c}</td>' if i < left else f"<td>{c}</td>")
                         for i, c in enumerate(r)) + "</tr>" for r in rows
    )
    return f"<table><thead><tr>{th}</tr></thead><tbody>{body}</tbody></table>"


def _kv(rows: Sequence[tuple[str, str]]) -> str:
    """A two-column table of (label, already-escaped value) rows."""
    body = "".join(f'<tr><th class="l">{_e(k)}</th><td class="l">{v}</td></tr>' for k, v in rows)
    return f"<table><tbody>{body}</tbody></table>"


def _swatch(cid: int) -> str:
    from app.reports.ontology import class_rgb

    r, g, b = class_rgb(cid)
    return f'<span class="swatch" style="background:rgb({r},{g},{b})"></span>'


# ---------------------------------------------------------------------- sections
def _overview(c: VersionContent) -> str:
    r, p = c.report, c.profile
    rows: list[tuple[str, str]] = [
        ("profile", _e(c.name)),
        ("version", _e(c.version)),
        ("kind", _e(r.get("kind", "–"))),
        ("sensor", _e(p.get("sensor_model", "–"))),
        ("intensity units", _e(p.get("intensity_units", "–"))),
        ("classifier", _e(p.get("classifier", "–"))),
    ]
    for key in ("base_version", "reference_profile", "reference_version", "fit_seconds",
                "transferred_labels"):
        if key in r:
            rows.append((key.replace("_", " "), fmt(r[key], 1)))
    data = r.get("data")
    if isinstance(data, list) and data:
        items = []
        for d in data:
            if isinstance(d, dict):
                extra = ", ".join(f"{_e(k)} {fmt(v, 0) if isinstance(v, int | float) else _e(v)}"
                                  for k, v in d.items() if k != "source")
                items.append(f"{_e(d.get('source', '?'))}" + (f" ({extra})" if extra else ""))
            else:
                items.append(_e(d))
        rows.append(("fitted from", "<br>".join(items)))
    rows.append(("plot data", _e(c.plot_data_source)))
    return f"<section><h2>Version</h2>{_kv(rows)}</section>"


def _alpha_section(c: VersionContent) -> str:
    a = c.report.get("alpha_model")
    pd = (c.plot_data or {}).get("alpha")
    rows: list[tuple[str, str]] = []
    if isinstance(a, dict):
        labels = {
            "training_points": "training points (eq. 6 ground truth)",
            "mae_rad": "α model MAE on its training points (rad)",
            "geometric_mae_rad": "geometric α MAE on the same points (rad)",
            "heldout_mae_rad": "α model MAE on held-out blocks (rad)",
            "beats_geometric_alpha_on_class_separation": "α model beats geometric α on "
            "class separation",
        }
        for k, label in labels.items():
            if k in a:
                rows.append((label, fmt(a[k], 4)))
        if "separation_measure" in a:
            rows.append(("separation measure", _e(a["separation_measure"])))
    if isinstance(pd, dict) and pd.get("points"):
        rows.append(("plotted points with eq. 6 ground truth", fmt(int(pd["points"]))))
        rows.append(("α model MAE on them (rad)", fmt(pd.get("mae_model_rad"), 4)))
        rows.append(("geometric α MAE on them (rad)", fmt(pd.get("mae_geometric_rad"), 4)))
    if not rows:
        return ""
    return f"<section><h2>α model</h2>{_kv(rows)}</section>"


def _modes_section(c: VersionContent) -> str:
    t = c.mode_table
    if not t:
        return ""
    ids = t.get("class_ids") or []
    names = t.get("names") or [str(i) for i in ids]
    modes = t.get("modes") or []
    spreads = t.get("spreads") or [None] * len(ids)
    counts = t.get("counts") or [None] * len(ids)
    rows = [[_swatch(int(i)) + _e(n), fmt(int(i)), fmt(_f(m), 1), fmt(_f(s), 1),
             fmt(int(k)) if isinstance(k, int) else fmt(k)]
            for n, i, m, s, k in zip(names, ids, modes, spreads, counts, strict=False)]
    units = _e(t.get("units", "counts*m^2"))
    space = _e(t.get("space", "linear"))
    return (f"<section><h2>Mode table</h2><p class=\"note\">units: {units}; distance: {space}"
            "</p>" + _table(["class", "id", "mode", "spread", "points"], rows) + "</section>")


def _f(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else None


def _validation_section(c: VersionContent) -> str:
    scores = c.scores()
    if not scores:
        return ""
    classes = list(dict.fromkeys(k for s in scores for k in s.iou))
    rows = [[_e(s.model), _e(s.protocol.replace("_", " "))]
            + [fmt(s.iou.get(k)) for k in classes] + [f"<b>{fmt(s.miou)}</b>"] for s in scores]
    val = c.report.get("validation") or {}
    notes = []
    if isinstance(val, dict):
        for k in ("computed_on", "method", "note"):
            if isinstance(val.get(k), str):
                notes.append(_e(val[k]))
        proto = val.get("protocol")
        if isinstance(proto, dict):
            notes += [f"{_e(k.replace('_', ' '))}: {_e(v)}" for k, v in proto.items()]
    head = ["model", "protocol"] + [_e(k) for k in classes] + ["mIoU"]
    conf = "".join(_confusion_table(m, e) for m, e in c.confusions().items())
    note = "".join(f'<p class="note">{n}</p>' for n in notes)
    return (f"<section><h2>Validation (IoU %)</h2>{_table(head, rows, left=2)}{note}{conf}"
            "</section>")


def _confusion_table(model: str, entry: Mapping[str, Any]) -> str:
    m = entry.get("matrix") or []
    names = [str(n) for n in entry.get("names") or []]
    if not m or not names:
        return ""
    cols = names + (["other"] if len(m[0]) == len(names) + 1 else [])
    rows = [[_e(n)] + [fmt(int(v)) for v in row] for n, row in zip(names, m, strict=False)]
    return (f"<p class=\"note\">Confusion matrix ({_e(model)}, paper protocol; rows: true "
            "class, columns: predicted)</p>" + _table(["true \\ predicted", *map(_e, cols)], rows))


def _q_section(c: VersionContent) -> str:
    q = c.q
    if not q:
        return ""
    fit = as_dict(q.get("fit"))
    dom = q.get("domain") or [None, None]
    rows: list[tuple[str, str]] = [
        ("domain (m)", f"{fmt(_f(dom[0]), 2)} – {fmt(_f(dom[1]), 2)}"),
        ("coefficients (scaled variable, lowest degree first)",
         ", ".join(f"{float(v):.6g}" for v in q.get("coefficients", []))),
    ]
    for k, label in (("degree", "degree"), ("bin_width_m", "bin width (m)"),
                     ("abscissa", "ratio placed at"), ("n_ratios", "ratios fitted"),
                     ("n_bins", "range bins"), ("rmse", "RMSE"),
                     ("max_abs_residual", "max |residual|")):
        if k in fit:
            rows.append((label, fmt(fit[k], 3)))
    per = as_dict(fit.get("classes"))
    crow = [[_swatch(int(e.get("id", 0))) + _e(n), fmt(e.get("bins_used")),
             fmt(_f(e.get("median_ratio_over_fit")), 3)] for n, e in per.items()
            if isinstance(e, dict)]
    table = _table(["class", "bins used", "median ratio / fit"], crow) if crow else ""
    return f"<section><h2>Q(r)</h2>{_kv(rows)}{table}</section>"


def _figure_html(p: Plot, images: ImageMode) -> str:
    if p.png is None:
        body = f'<div class="missing">{_e(p.missing or "not available")}</div>'
    elif images == "inline":
        data = base64.b64encode(p.png).decode("ascii")
        body = f'<img alt="{_e(p.title)}" src="data:image/png;base64,{data}">'
    else:
        body = f'<img alt="{_e(p.title)}" src="{_e(p.key)}.png">'
    return (f'<figure id="plot-{_e(p.key)}"><h2>{_e(p.title)}</h2>{body}'
            f"<figcaption>{_e(p.caption)}</figcaption></figure>")


def _raw_json(report: Mapping[str, Any]) -> str:
    shown = dict(report)
    if "plots" in shown:
        size = len(json.dumps(shown["plots"]))
        shown["plots"] = f"(plot data, {size / 1024:.0f} kB: drawn above)"
    text = json.dumps(shown, indent=2, default=str, allow_nan=True)
    return f"<section><details><summary>report.json</summary><pre>{_e(text)}</pre></details>" \
           "</section>"


def live_html(name: str, version: int, *, active: bool | None,
              active_version: int | None = None, versions: Sequence[int] = (),
              links: bool = True) -> str:
    """The part of the page that changes without the version changing: the active badge and,
    with ``links``, the links to the viewer, the JSON report and the other versions.

    ``active``: whether ``version`` is the profile's active version (None: unknown, no badge);
    ``active_version`` names the one that is, when it is another.
    """
    badge = ""
    if active is True:
        badge = '<span class="badge active" id="active-badge">active</span>'
    elif active is False:
        which = f": v{active_version} is" if active_version is not None else ""
        badge = f'<span class="badge" id="active-badge">not active{which}</span>'
    nav = ""
    if links:
        others = " ".join(
            f'<a href="/profiles/{_e(name)}/{v}/report">v{v}</a>' if v != version
            else f"<b>v{v}</b>" for v in versions
        )
        nav = (f'<a href="/">viewer</a> · <a href="/profiles/{_e(name)}/versions/'
               f'{version}/report">report.json</a>' + (f" · versions: {others}" if others
                                                       else ""))
    parts = [p for p in (badge, nav) if p]
    return f'<p id="live">{" · ".join(parts)}</p>' if parts else ""


@dataclass(frozen=True)
class VersionPage:
    """A version's page without its live part: a function of the version's files only."""

    name: str
    version: int
    html: str  # holds LIVE_SLOT once

    def with_live(self, *, active: bool | None, active_version: int | None = None,
                  versions: Sequence[int] = (), links: bool = True) -> str:
        """The whole page, with the live part as of now."""
        return self.html.replace(LIVE_SLOT, live_html(
            self.name, self.version, active=active, active_version=active_version,
            versions=versions, links=links), 1)


def render_page(content: VersionContent, plots: Sequence[Plot] | None = None, *,
                images: ImageMode = "inline") -> VersionPage:
    """The page of ``content`` without its live part (``content.active`` and
    ``content.versions`` are not read)."""
    if plots is None:
        plots = render_plots(content)
    c = content
    figs = "".join(_figure_html(p, images) for p in plots)
    sections = "".join(s for s in (_overview(c), _alpha_section(c), _modes_section(c),
                                   _q_section(c), _validation_section(c)) if s)
    html_text = (
        "<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\">"
        "<meta name=\"viewport\" content=\"width=device-width,initial-scale=1\">"
        f"<title>{_e(c.name)} v{c.version} — calibration report</title>"
        f"<style>{_CSS}</style></head><body>"
        f"<header><h1>Calibration report: {_e(c.name)} version {c.version}</h1>"
        f"<p>{_e(c.report.get('kind', ''))}</p>{LIVE_SLOT}</header><main>"
        f"<div class=\"grid\">{sections}</div>"
        f"<div class=\"grid\">{figs}</div>{_raw_json(c.report)}</main></body></html>"
    )
    return VersionPage(c.name, c.version, html_text)


def render_html(
    content: VersionContent,
    plots: Sequence[Plot] | None = None,
    *,
    images: ImageMode = "inline",
    links: bool = True,
) -> str:
    """The whole page, live part from ``content.active`` / ``content.versions``. ``links``: add
    links to the service (JSON report, viewer, versions)."""
    return render_page(content, plots, images=images).with_live(
        active=content.active, versions=content.versions, links=links)


def write_report(directory: str | Path, content: VersionContent) -> Path:
    """Write ``index.html`` and one PNG per drawn plot into ``directory``; returns index.html."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    plots = render_plots(content)
    for p in plots:
        if p.png is not None:
            (out / f"{p.key}.png").write_bytes(p.png)
    index = out / "index.html"
    index.write_text(render_html(content, plots, images="files", links=False), encoding="utf-8")
    return index


def render_version_page(name: str, version: int, files: Mapping[str, bytes]) -> VersionPage:
    """The served page of one stored version (images inline), without its live part."""
    return render_page(VersionContent.from_files(name, version, files), images="inline")
