"""Hostile input against ``datakit report`` (issue 20): run folders whose names look like HTML, picture bombs and
FIFOs under DIR, damaged run files, links and FIFOs at the output."""

from __future__ import annotations

import json
import os
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from typer.testing import CliRunner

from datakit.errors import OutputNotWritableError, RunFileError
from pipelines.cli import app
from pipelines.report import ReportConfig, run
from pipelines.report.figures import bgr_png
from pipelines.report.html import esc, external_references, page
from tests.pipelines.scoring.logs import route, write_route_dir

USER = b"the user's own bytes\n"
_SUMMARY = {"stage": "train-mpn", "steps": 3, "epochs": 1.0, "stopped": "epochs", "seconds": 1.0,
            "final": {"step": 3, "val": {"total": 0.5}}, "best": {"step": 3, "val_loss": 0.5}}


def _png_bomb(width: int = 30000, height: int = 30000) -> bytes:
    """A few hundred bytes declaring ``width`` × ``height`` px (a real bomb inflates; this one need not)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 4096)) + \
        chunk(b"IEND", b"")


def _run_dir(root: Path, name: str = "mpn") -> Path:
    d = root / name
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({"format": "datakit-run", "stage": "train-mpn", "config": {}}))
    (d / "summary.json").write_text(json.dumps(_SUMMARY))
    (d / "curves.png").write_bytes(bgr_png(np.full((8, 8, 3), 90, np.uint8)))
    return d


@pytest.mark.parametrize("name", ["mpn src=x", 'x" onerror="y', "a href=https:", "<img src=z>", "s style=url(a)",
                                  "@import b", "runs & co"])
def test_a_run_folder_named_like_html_is_reported(tmp_path: Path, name: str) -> None:
    _run_dir(tmp_path / "dir", name)
    s = run(ReportConfig(root=tmp_path / "dir", out=tmp_path / "r.html"))
    text = (tmp_path / "r.html").read_text()
    assert "training" in s.sections and external_references(text) == [] and esc(name) in text


@settings(max_examples=60, deadline=None)
@given(text=st.text(max_size=30))
def test_escaped_text_anywhere_never_looks_like_a_reference(text: str) -> None:
    body = f'<p title="{esc(text)}">{esc(text)}</p><img src="data:image/png;base64,AA" alt="{esc(text)}">'
    assert external_references(page(text, [("a", text, body)])) == []


@pytest.mark.parametrize("picture", ["topdown", "curves"])
def test_a_picture_bomb_is_named_not_decoded(tmp_path: Path, picture: str) -> None:
    if picture == "topdown":
        d = write_route_dir(tmp_path / "dir", "r0_s0", route())
        (d / "topdown.png").write_bytes(_png_bomb())
    else:
        (_run_dir(tmp_path / "dir") / "curves.png").write_bytes(_png_bomb())
    run(ReportConfig(root=tmp_path / "dir", out=tmp_path / "r.html"))
    text = (tmp_path / "r.html").read_text()
    assert f"{picture}.png: not shown (declares 30000x30000 px (900,000,000 pixels)" in text
    assert "max_image_pixels" in text and str(tmp_path) not in text


@pytest.mark.parametrize("picture", ["topdown", "curves"])
def test_a_fifo_in_place_of_a_picture_is_named_not_waited_on(tmp_path: Path, picture: str) -> None:
    if picture == "topdown":
        d = write_route_dir(tmp_path / "dir", "r0_s0", route())
        os.mkfifo(d / "topdown.png")
    else:
        d = _run_dir(tmp_path / "dir")
        (d / "curves.png").unlink()
        os.mkfifo(d / "curves.png")
    run(ReportConfig(root=tmp_path / "dir", out=tmp_path / "r.html"))
    assert f"{picture}.png: not shown (not a regular file" in (tmp_path / "r.html").read_text()


@pytest.mark.parametrize("file, text", [
    ("summary.json", '{"steps": "3"}'), ("summary.json", '{"steps": 3, "epochs": NaN}'),
    ("summary.json", '{"steps": 3, "epochs": 1, "stopped": "x", "seconds": 1, "final": {"val": []}, "best": {}}'),
    ("summary.json", "[" * 5000 + "]" * 5000), ("summary.json", '{"steps": 3'), ("summary.json", "fifo"),
    ("config.json", "fifo"), ("config.json", '{"format": "datakit-run"'),
    ("ablation-val.json", '{"embeddings": ["eta"], "combo": "brn", "merge": "conv", "split": "val", '
                          '"values": {"left": {"near": 1}}, "counts": {}}'),
])
def test_a_damaged_run_file_stops_the_report_in_one_line(tmp_path: Path, file: str, text: str) -> None:
    d = _run_dir(tmp_path / "dir")
    path = d / file
    if path.exists():
        path.unlink()
    if text == "fifo":
        os.mkfifo(path)
    else:
        path.write_text(text)
    res = CliRunner().invoke(app, ["report", str(tmp_path / "dir"), "--out", str(tmp_path / "r.html")])
    assert res.exit_code == 1 and "datakit bug" not in res.output, res.output
    assert file in res.output and len(res.output.strip().splitlines()) == 1, res.output
    assert not (tmp_path / "r.html").exists()


def test_grid_results_of_the_wrong_types_stop_the_report(tmp_path: Path) -> None:
    root = tmp_path / "dir"
    root.mkdir()
    (root / "results.json").write_text(json.dumps({"format": "datakit-study-results", "closed_loop": None,
                                                   "open_loop": {"brn": {"seeds": {}, "mean": {"w5_l1": "0.1"}}}}))
    _run_dir(root)
    with pytest.raises(RunFileError, match=r"results\.json: open_loop\.brn\.mean\.w5_l1 must be a finite number"):
        run(ReportConfig(root=root, out=tmp_path / "r.html"))


@pytest.mark.parametrize("out", ["link", "fifo", "link to a report"])
def test_the_page_is_never_written_through_a_link_or_into_a_fifo(tmp_path: Path, out: str) -> None:
    _run_dir(tmp_path / "dir")
    victim = tmp_path / "victim.html"
    if out == "link to a report":
        run(ReportConfig(root=tmp_path / "dir", out=victim))
    else:
        victim.write_bytes(USER)
    before = victim.read_bytes()
    target = tmp_path / "r.html"
    if out == "fifo":
        os.mkfifo(target)
    else:
        target.symlink_to(victim)
    with pytest.raises(OutputNotWritableError, match="refusing to replace r.html with the report"):
        run(ReportConfig(root=tmp_path / "dir", out=target))
    assert victim.read_bytes() == before


def test_a_temporary_name_planted_as_a_link_is_replaced(tmp_path: Path) -> None:
    _run_dir(tmp_path / "dir")
    victim = tmp_path / "victim"
    victim.write_bytes(USER)
    (tmp_path / f"r.html.{os.getpid()}.partial").symlink_to(victim)
    (tmp_path / "r.html.partial").symlink_to(victim)
    run(ReportConfig(root=tmp_path / "dir", out=tmp_path / "r.html"))
    assert victim.read_bytes() == USER and (tmp_path / "r.html").read_text().startswith("<!DOCTYPE html>")


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=st.text(st.characters(blacklist_characters="/\0", blacklist_categories=("Cs",)), min_size=1,
                    max_size=16).filter(lambda s: s not in (".", "..") and not s.startswith(".")))
def test_any_run_folder_name_gives_a_self_contained_report(tmp_path_factory: pytest.TempPathFactory,
                                                           name: str) -> None:
    root = tmp_path_factory.mktemp("r")
    try:
        _run_dir(root / "dir", name)
    except OSError:                                   # a name this file system refuses
        return
    run(ReportConfig(root=root / "dir", out=root / "r.html"))
    assert external_references((root / "r.html").read_text()) == []
