"""``report.html``: one self-contained page per run (images inlined, no network), for a browser.

Sections: the run summary, ATE and RPE, the trajectory plot, the mesh picture, every pair tried
with filters (kind, decision, rule text), and the configuration. The page's script only filters
the edge table; a URL fragment such as ``#decision=rejected&kind=loop`` sets the filters on load,
so a filtered view can be linked.
"""

from __future__ import annotations

import base64
import html
from pathlib import Path

from ..graph.filters import Rule

EDGE_COLUMNS_SHOWN = ("i", "j", "kind", "context", "success", "inliers", "overlap", "accepted", "rule", "decided_by")
STAT_KEYS = ("rmse", "mean", "median", "std", "min", "max", "count")

STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1100px; color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; margin-top: 1.6em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; font-size: 0.9em; } td, th { padding: 2px 8px; border-bottom: 1px solid #eee; }
th { text-align: left; background: #f4f4f4; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
tr.accepted td { background: #eefbea; } tr.rejected td { background: #fdeeee; } tr.failed td { color: #999; }
tr.segment td { background: #eef3fb; }
img { max-width: 100%; border: 1px solid #ddd; } pre { background: #f7f7f7; padding: 1em; overflow-x: auto; }
#filters { margin: 0.5em 0; } #filters label { margin-right: 1em; }
"""

SCRIPT = """
(function () {
  var rows = Array.prototype.slice.call(document.querySelectorAll('#edges tbody tr'));
  var kind = document.getElementById('kind'), decision = document.getElementById('decision');
  var rule = document.getElementById('rule'), shown = document.getElementById('shown');
  function apply() {
    var n = 0, text = rule.value.toLowerCase();
    rows.forEach(function (r) {
      var ok = (kind.value === 'all' || r.dataset.kind === kind.value) &&
               (decision.value === 'all' || r.dataset.decision === decision.value) &&
               (text === '' || r.dataset.rule.toLowerCase().indexOf(text) >= 0);
      r.style.display = ok ? '' : 'none';
      if (ok) { n += 1; }
    });
    shown.textContent = n + ' of ' + rows.length + ' pairs shown';
  }
  location.hash.replace(/^#/, '').split('&').forEach(function (kv) {
    var p = kv.split('='), el = {kind: kind, decision: decision, rule: rule}[p[0]];
    if (el && p.length === 2) { el.value = decodeURIComponent(p[1]); }
  });
  [kind, decision].forEach(function (el) { el.addEventListener('change', apply); });
  rule.addEventListener('input', apply);
  apply();
  document.body.dataset.ready = '1';
})();
"""


def _e(value) -> str:
    return html.escape(str(value))


def _png(data: bytes | None, alt: str) -> str:
    if not data:
        return f"<p>No {_e(alt)} in this run.</p>"
    return f'<img alt="{_e(alt)}" src="data:image/png;base64,{base64.b64encode(data).decode()}">'


def _stats_table(columns: dict[str, dict]) -> str:
    head = "".join(f"<th>{_e(k)}</th>" for k in STAT_KEYS)
    body = "".join(
        f"<tr><th>{_e(name)}</th>"
        + "".join(f'<td class="num">{_e(_number(stats.get(k)))}</td>' for k in STAT_KEYS)
        + "</tr>"
        for name, stats in columns.items()
    )
    return f"<table><tr><th></th>{head}</tr>{body}</table>"


def _number(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "" if v is None else str(v)


def decision_of(edge: dict) -> str:
    """failed, accepted, segment (the poses of a segment apart from the trajectory rest on it) or
    rejected."""
    if edge.get("success") != "1":
        return "failed"
    if edge.get("rule") == Rule.SEGMENT:
        return "segment"
    return "accepted" if edge.get("accepted") == "1" else "rejected"


def _edges_table(edges: list[dict]) -> str:
    kinds = sorted({e.get("kind") or e.get("context", "") for e in edges} - {""})
    options = "".join(f'<option value="{_e(k)}">{_e(k)}</option>' for k in kinds)
    filters = (
        '<div id="filters">'
        f'<label>kind <select id="kind"><option value="all">all</option>{options}</select></label>'
        '<label>decision <select id="decision"><option value="all">all</option><option>accepted</option>'
        "<option>segment</option><option>rejected</option><option>failed</option></select></label>"
        '<label>rule or reason contains <input id="rule" type="text"></label>'
        '<span id="shown"></span></div>'
    )
    head = "".join(f"<th>{_e(c)}</th>" for c in EDGE_COLUMNS_SHOWN)
    rows = []
    for e in edges:
        d = decision_of(e)
        text = f"{e.get('rule', '')} {e.get('decided_by', '')} {e.get('reason', '')}"
        cells = "".join(f"<td>{_e(e.get(c, ''))}</td>" for c in EDGE_COLUMNS_SHOWN)
        rows.append(
            f'<tr class="{d}" data-kind="{_e(e.get("kind") or e.get("context", ""))}" '
            f'data-decision="{d}" data-rule="{_e(text)}">{cells}</tr>'
        )
    return f'{filters}<table id="edges"><thead><tr>{head}</tr></thead><tbody>{"".join(rows)}</tbody></table>'


def render_report(
    title: str,
    summary_rows: list[tuple[str, str]],
    evaluation: dict | None,
    edges: list[dict],
    config_text: str,
    images: dict[str, bytes | None],
) -> str:
    """The page as one string; every value from the run is escaped, images are inlined."""
    summary = "".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in summary_rows)
    if evaluation:
        ev = evaluation
        rpe = ev.get("rpe") or {}
        tables = {"ATE (m)": ev.get("ate_m", {})}
        if rpe:
            tables[f"RPE translation (m), delta {rpe.get('delta')} {rpe.get('delta_unit')}"] = rpe.get("trans_m", {})
            tables["RPE rotation (deg)"] = rpe.get("rot_deg", {})
        align = ev.get("alignment", {}).get("method", "")
        accuracy = f"<p>Alignment: {_e(align)}; ground truth: {_e(ev.get('ground_truth', ''))}.</p>" + _stats_table(
            tables
        )
    else:
        accuracy = "<p>No ground truth for this sequence: no ATE or RPE.</p>"
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{_e(title)}</title><style>{STYLE}</style></head><body>"
        f"<h1>{_e(title)}</h1>"
        f"<h2>Summary</h2><table>{summary}</table>"
        f"<h2>Accuracy</h2>{accuracy}"
        f"<h2>Trajectory</h2>{_png(images.get('trajectory.png'), 'trajectory plot')}"
        f"<h2>Mesh</h2>{_png(images.get('mesh.png'), 'mesh picture')}"
        f"<h2>Pairs and edge decisions</h2>{_edges_table(edges)}"
        f"<h2>Configuration</h2><pre>{_e(config_text)}</pre>"
        f"<script>{SCRIPT}</script></body></html>\n"
    )


def read_images(out: Path, names=("trajectory.png", "mesh.png")) -> dict[str, bytes | None]:
    return {n: (out / n).read_bytes() if (out / n).is_file() else None for n in names}


def fragment(**filters: str) -> str:
    """The URL fragment that opens the page with these filters (kind, decision, rule)."""
    return "#" + "&".join(f"{k}={v}" for k, v in filters.items())
