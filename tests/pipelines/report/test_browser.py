"""The report in a real browser: headless Chromium renders a screenshot that is not blank and a DOM that holds
the tables. Chromium is Debian's ``chromium`` (``make test`` installs it when it can); without it the test
is skipped, saying so."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import cv2
import pytest

from pipelines.report import ReportConfig, run


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser"):
        found = shutil.which(name)
        if found:
            return found
    return "/usr/bin/chromium" if os.access("/usr/bin/chromium", os.X_OK) else None


CHROMIUM = _chromium()
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="chromium not found on PATH or at /usr/bin/chromium "
                                                         "(Debian: apt-get install -y chromium; `make test` does it "
                                                         "when run as root with apt)")


def _browser(url: str, profile: Path, *args: str) -> subprocess.CompletedProcess[str]:
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           f"--user-data-dir={profile}", "--window-size=1200,2000", *args, url]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=180, check=False)


def test_report_renders_in_chromium(study: Path, tmp_path: Path) -> None:
    out = tmp_path / "report.html"
    run(ReportConfig(root=study, out=out, n_boot=200))
    url = out.resolve().as_uri()
    shot = tmp_path / "shot.png"
    done = _browser(url, tmp_path / "profile1", f"--screenshot={shot}")
    assert shot.exists(), f"no screenshot (exit {done.returncode}): {done.stderr[-2000:]}"
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (2000, 1200)
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    assert float(gray.std()) > 10.0, "the screenshot is blank"
    assert (gray < 128).mean() > 0.01                  # text, tables and figures drew dark pixels
    dom = _browser(url, tmp_path / "profile2", "--dump-dom")
    assert dom.returncode == 0, dom.stderr[-2000:]
    for ident in ("closed-loop-results", "closed-loop-routes", "closed-loop-paper", "provenance-software"):
        assert f'id="{ident}"' in dom.stdout
    assert dom.stdout.count("<table") >= 10 and "<caption>frames per town</caption>" in dom.stdout
    assert dom.stdout.count('src="data:image/png;base64,') >= 6   # balance figure, 4 frames, strip plot


# Appended to a copy of the page only: the report itself carries no script.
_PROBE = """<script>
var v = document.querySelector('video');
v.addEventListener('loadedmetadata', function () { document.title = 'duration=' + v.duration; });
v.addEventListener('error', function () { document.title = 'error=' + (v.error && v.error.code); });
</script>"""


def test_the_report_video_plays_in_chromium(study_copy: Path, tmp_path: Path) -> None:
    import re

    import numpy as np

    from pipelines.drive.record import VideoRecorder

    route_dir = sorted(study_copy.rglob("route.json"))[0].parent
    rec = VideoRecorder(route_dir / "front.mp4", "mp4", 10.0)
    for i in range(20):                                     # 2 s; odd sides, padded for 4:2:0
        frame = np.zeros((97, 129, 3), np.uint8)
        frame[:, : 6 * i] = (40, 200, 90)
        rec.add(frame)
    rec.close()
    out = tmp_path / "report.html"
    run(ReportConfig(root=study_copy, out=out, n_boot=50))
    html = out.read_text()
    assert html.count("<video") == 1 and "rollout videos (1)" in html
    probe = tmp_path / "probe.html"
    probe.write_text(html.replace("</body>", _PROBE + "</body>"))
    dom = _browser(probe.resolve().as_uri(), tmp_path / "profile3", "--virtual-time-budget=15000", "--dump-dom")
    title = re.search(r"<title>([^<]*)</title>", dom.stdout)
    assert title is not None, dom.stderr[-2000:]
    assert title.group(1).startswith("duration="), title.group(1)
    assert float(title.group(1).split("=")[1]) == pytest.approx(2.0, abs=0.2)
