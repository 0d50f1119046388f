"""report.html in a real headless browser (Debian's chromium): it renders, its script runs
without errors, and the edge filters (set from the URL fragment) show the right rows."""

from __future__ import annotations

import csv
import shutil
import subprocess

import cv2
import numpy as np
import pytest

from omslam.graph.filters import Rule
from omslam.pipeline.html import decision_of, fragment, render_report

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
needs_browser = pytest.mark.skipif(CHROMIUM is None, reason="chromium is installed by .ci/run (Debian's package)")


def browser(*args: str) -> subprocess.CompletedProcess:
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--enable-logging=stderr", "--v=0", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


@needs_browser
def test_report_page_renders_and_filters_in_chromium(demo_run, tmp_path):
    out, _ = demo_run
    page = out / "report.html"
    assert page.is_file()
    edges = list(csv.DictReader((out / "edges.csv").open()))
    shot = tmp_path / "page.png"
    for filters in ({}, {"decision": "accepted", "kind": "loop"}, {"decision": "rejected"}, {"rule": "chain"}):
        # The unfiltered page's picture in the same start of the browser (1.4 s of CPU each).
        picture = [f"--screenshot={shot}", "--window-size=1200,2400"] if not filters else []
        res = browser(*picture, "--dump-dom", page.as_uri() + fragment(**filters))
        assert res.returncode == 0 and 'data-ready="1"' in res.stdout, res.stderr[-2000:]
        assert "Uncaught" not in res.stderr, res.stderr[-2000:]
        expected = [
            e
            for e in edges
            if filters.get("decision", decision_of(e)) == decision_of(e)
            and filters.get("kind", e["kind"] or e["context"]) == (e["kind"] or e["context"])
            and filters.get("rule", "") in f"{e['rule']} {e['decided_by']} {e['reason']}".lower()
        ]
        assert f"{len(expected)} of {len(edges)} pairs shown" in res.stdout, (filters, len(expected))
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (2400, 1200)
    assert img.std() > 20 and (img < 250).any(axis=2).mean() > 0.05  # text, tables and the inlined pictures


def test_report_page_escapes_what_the_run_holds():
    edges = [{"i": "0", "j": "1", "kind": "odometry", "success": "1", "accepted": "1", "rule": "<b>x</b>"}]
    page = render_report("a <run>", [("frames", "<2>")], None, edges, "note: <script>", {})
    assert "<b>x</b>" not in page and "&lt;b&gt;x&lt;/b&gt;" in page and "a &lt;run&gt;" in page
    assert page.count("<script>") == 1  # the page's own
    assert "No ground truth" in page and "No trajectory plot" in page


def test_inlined_pictures_decode(demo_run):
    import base64
    import re

    out, _ = demo_run
    images = re.findall(r'src="data:image/png;base64,([^"]+)"', (out / "report.html").read_text())
    assert len(images) == 2  # trajectory and mesh
    for b64 in images:
        img = cv2.imdecode(np.frombuffer(base64.b64decode(b64), np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.size > 0


def test_a_segments_edges_are_their_own_decision_on_the_page():
    """A segment's edges are kept (its poses rest on them), not rejected, though the trajectory
    does not use them: the page shows and filters them as such."""
    edge = {"i": "6", "j": "7", "kind": "odometry", "success": "1", "accepted": "0", "rule": Rule.SEGMENT.value}
    assert decision_of(edge) == "segment"
    assert decision_of({**edge, "rule": Rule.UNREGISTERED.value}) == "rejected"
    page = render_report("r", [], None, [edge], "", {})
    assert 'data-decision="segment"' in page and "<option>segment</option>" in page
