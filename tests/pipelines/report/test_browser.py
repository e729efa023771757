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
