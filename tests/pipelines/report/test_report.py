"""The report stage: sections found per kind of DIR, self-containment, escaping, determinism, outputs, CLI."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from datakit.errors import ConfigError, InputNotFoundError, OutputNotWritableError, RouteLogError
from pipelines.cli import app
from pipelines.report import SECTIONS, ReportConfig, external_references, run
from pipelines.report.figures import PNG_SIGNATURE, bgr_png
from pipelines.report.sections.dataset import quarantine_reasons, sample_keys
from pipelines.report.sections.provenance import config_hash, seeds_of
from pipelines.scoring import LEADERBOARD_2X
from tests.pipelines.report.conftest import HOSTILE
from tests.pipelines.scoring.logs import route, write_route_dir


def _data(text: str, name: str):
    m = re.search(rf'<script type="application/json" id="data-{name}">(.*?)</script>', text, re.S)
    assert m, f"no data-{name}"
    return json.loads(m.group(1))


@pytest.fixture(scope="module")
def report(study: Path, tmp_path_factory: pytest.TempPathFactory) -> str:
    out = tmp_path_factory.mktemp("out") / "report.html"
    summary = run(ReportConfig(root=study, out=out, n_boot=200))
    assert summary.sections == ("dataset", "closed-loop", "provenance")
    assert summary.line().startswith(f"wrote {out} (") and summary.line().endswith("dataset, closed-loop, provenance")
    return out.read_text(encoding="utf-8")


def test_registry_order_and_names() -> None:
    assert [s.name for s in SECTIONS] == ["dataset", "training", "grid", "closed-loop", "ablation", "provenance"]
    assert [s.always for s in SECTIONS] == [False] * 5 + [True]


def test_study_report_is_self_contained(report: str) -> None:
    assert "http://" not in report and "https://" not in report
    assert external_references(report) == []
    assert report.startswith("<!DOCTYPE html>") and report.count("<section id=") == 3
    imgs = re.findall(r'<img src="([^"]{0,30})', report)
    assert imgs and all(src.startswith("data:image/png;base64,") for src in imgs)


def test_dataset_section(report: str) -> None:
    data = _data(report, "dataset")
    assert len(data) == 1 and data[0]["path"] == "dataset"
    stats = data[0]["stats"]
    assert stats["frames_seen"] == 36 and stats["frames_quarantined"] == 1 and stats["frames"] == 35
    assert sum(stats["counts"]["split"].values()) == 35
    q = data[0]["quarantine"]
    assert q["frames"] == 1 and q["records"] == 1 and q["reasons"][0]["frames"] == 1
    assert "/rgb_front/" not in q["reasons"][0]["reason"]          # the kind, without the file
    assert len(data[0]["samples"]) == 4 and data[0]["fields"]["speed"]["count"] == 35
    for caption in ("frames per split", "frames per town", "frames per weather", "frames per command",
                    "class balance: branch", "class balance: light", "class balance: lead_class",
                    "quarantine reasons"):
        assert f"<caption>{caption}</caption>" in report
    for key in data[0]["samples"]:
        assert f"<figcaption>{key}</figcaption>" in report


def test_closed_loop_section(report: str) -> None:
    data = _data(report, "closed-loop")["folders"][0]
    rows = data["results"]["rows"]
    assert [r["key"]["policy"] for r in rows] == ["autopilot", "straight", HOSTILE, "brn-conv<b>"]
    assert data["results"]["penalty"]["version"] == LEADERBOARD_2X.version
    assert len(data["runs"]) == 13 and data["runs"][0]["source"] == "eval/autopilot/r0_s0"
    hostile = next(r for r in data["runs"] if r["policy"] == HOSTILE)
    assert hostile["end"] == "agent_error" and hostile["in_per_km"] is None and hostile["ds_pct"] == 0.0
    assert 'id="closed-loop-results"' in report and 'id="closed-loop-routes"' in report
    assert 'id="closed-loop-paper"' in report and "98.85" in report
    assert f"penalty table {LEADERBOARD_2X.version}" in report
    assert report.count('data-slot="topdown"') == 13                 # the slot of every run, empty for now


def test_strings_from_inputs_are_escaped(report: str) -> None:
    assert '<script>alert' not in report and "&lt;script&gt;alert(&quot;x&quot;)&lt;/script&gt;" in report
    assert "brn-conv&lt;b&gt;" in report and "brn-conv<b>" not in report
    assert "https:&#47;&#47;example.org/a?b=1&amp;c=2" in report


def test_provenance_section(report: str) -> None:
    data = _data(report, "provenance")
    assert data["software"]["datakit"] == "0.1.0" and data["software"]["revision"]
    assert data["route_logs"]["route_dirs"] == 13 and data["route_logs"]["penalty_table"] == LEADERBOARD_2X.version
    configs = {c["path"]: c for c in data["configs"]}
    assert configs["eval/runs/brn-conv/config.json"]["seeds"] == ["loader.split_seed=0", "seed=1337"]
    assert "dataset/config.json" in configs and data["datasets"][0]["shards"] >= 3
    assert data["report"]["n_boot"] == 200 and data["report"]["root"] == "study"


def test_same_inputs_same_bytes_wherever_they_lie(study: Path, study_copy: Path, tmp_path: Path) -> None:
    a, b, c = tmp_path / "a.html", tmp_path / "b.html", tmp_path / "c.html"
    run(ReportConfig(root=study, out=a, n_boot=100))
    run(ReportConfig(root=study, out=b, n_boot=100))
    run(ReportConfig(root=study_copy, out=c, n_boot=100))
    assert a.read_bytes() == b.read_bytes() == c.read_bytes()


def test_dataset_alone_and_evaluation_alone(study: Path, tmp_path: Path) -> None:
    summary = run(ReportConfig(root=study / "dataset", out=tmp_path / "ds.html", sample_frames=1))
    assert summary.sections == ("dataset", "provenance")
    assert _data((tmp_path / "ds.html").read_text(), "dataset")[0]["path"] == "."
    summary = run(ReportConfig(root=study / "eval" / "runs", out=tmp_path / "runs.html"))
    assert summary.sections == ("closed-loop", "provenance")
    text = (tmp_path / "runs.html").read_text()
    assert "baselines missing: autopilot, straight" in text


def test_nothing_to_report(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputNotFoundError, match="empty: nothing to report: no section found its inputs "
                                                 "\\(dataset, training, grid, closed-loop, ablation\\)"):
        run(ReportConfig(root=tmp_path / "empty", out=tmp_path / "r.html"))


def test_outputs_are_guarded(study_copy: Path, tmp_path: Path) -> None:
    inside = run(ReportConfig(root=study_copy, out=study_copy / "report.html", sample_frames=0))   # as a study does
    again = run(ReportConfig(root=study_copy, out=study_copy / "report.html", sample_frames=0))    # reads no .html
    assert inside.bytes == again.bytes and (study_copy / "report.html").read_bytes()
    (study_copy / "report.html").unlink()
    foreign = tmp_path / "notes.html"
    foreign.write_text("<html>my notes</html>")
    with pytest.raises(OutputNotWritableError, match="refusing to replace notes.html with the report"):
        run(ReportConfig(root=study_copy / "dataset", out=foreign, sample_frames=0))
    assert foreign.read_text() == "<html>my notes</html>"
    ours = tmp_path / "ours.html"
    run(ReportConfig(root=study_copy / "dataset", out=ours, sample_frames=0))
    run(ReportConfig(root=study_copy / "dataset", out=ours, sample_frames=0))    # replaces its own report
    with pytest.raises(ConfigError, match="ending in .html"):
        ReportConfig(root=study_copy, out=tmp_path / "r.pdf")


def test_a_malformed_route_log_stops_the_report(study_copy: Path, tmp_path: Path) -> None:
    (study_copy / "eval" / "straight" / "r0_s0" / "events.jsonl").write_text('{"t": 1}\n')
    with pytest.raises(RouteLogError, match="r0_s0/events.jsonl: 6 problem\\(s\\): line 1: frame is missing"):
        run(ReportConfig(root=study_copy, out=tmp_path / "r.html"))


def test_topdown_picture_fills_the_slot(tmp_path: Path) -> None:
    import numpy as np

    d = write_route_dir(tmp_path / "eval", "r0_s0", route())
    (d / "topdown.png").write_bytes(bgr_png(np.full((8, 8, 3), 200, np.uint8)))
    run(ReportConfig(root=tmp_path / "eval", out=tmp_path / "r.html"))
    text = (tmp_path / "r.html").read_text()
    assert '<img src="data:image/png;base64,' in text and 'class="topdown"' in text
    assert 'data-slot="topdown"' not in text


def test_quarantine_reasons_are_counted_by_kind() -> None:
    records = [
        {"episode": "e1", "frame": 3, "file": "e1/rgb_front/000003.jpg",
         "problems": ["e1/rgb_front/000003.jpg: truncated JPEG: no end-of-image marker FFD9 (678 bytes)"]},
        {"episode": "e2", "frame": 9, "file": "e2/rgb_front/000009.jpg",
         "problems": ["e2/rgb_front/000009.jpg: truncated JPEG: no end-of-image marker FFD9 (12 bytes)",
                      "e2/measurements/000009.json: speed must be finite, got NaN"]},
        {"episode": "e3", "frame": None, "file": "e3/episode.json", "frames": 40,
         "problems": ["e3/episode.json: missing"]},
    ]
    assert quarantine_reasons(records) == [
        {"reason": "missing", "frames": 40, "episodes": 1, "example": "e3/episode.json: missing"},
        {"reason": "truncated JPEG: no end-of-image marker FFD9 (N bytes)", "frames": 2, "episodes": 2,
         "example": "e1/rgb_front/000003.jpg: truncated JPEG: no end-of-image marker FFD9 (678 bytes)"},
        {"reason": "speed must be finite, got NaN", "frames": 1, "episodes": 1,
         "example": "e2/measurements/000009.json: speed must be finite, got NaN"}]


def test_sample_keys_spread_over_the_dataset() -> None:
    keys = [f"k{i}" for i in range(10)]
    assert sample_keys(keys, 4) == ["k0", "k3", "k6", "k9"]
    assert sample_keys(keys, 1) == ["k0"] and sample_keys(keys, 0) == [] and sample_keys(keys[:2], 5) == ["k0", "k1"]


def test_config_hash_and_seeds() -> None:
    assert config_hash({"b": 1, "a": [1, 2]}) == config_hash({"a": [1, 2], "b": 1})
    assert config_hash({"a": 1}) == "015abd7f5cc57a2dd94b7590f04ad8084273905ee33ec5cebeae62276a97f862"
    assert seeds_of({"seed": 1, "x": {"split_seed": 2, "y": [{"seed": 3}]}}) == ["seed=1", "x.split_seed=2",
                                                                              "x.y[0].seed=3"]


def test_png_encoding_is_a_png() -> None:
    import numpy as np

    assert bgr_png(np.zeros((4, 4, 3), np.uint8)).startswith(PNG_SIGNATURE)


def test_cli(study: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "cli.html"
    result = runner.invoke(app, ["report", str(study / "dataset"), "--out", str(out), "--sample-frames", "0"])
    assert result.exit_code == 0, result.output
    assert result.stdout.strip().startswith(f"wrote {out}") and out.exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    result = runner.invoke(app, ["report", str(empty), "--out", str(tmp_path / "x.html")])
    assert result.exit_code == 1
    assert result.output.strip().startswith("error: ") and "nothing to report" in result.output
    assert len(result.output.strip().splitlines()) == 1
    shutil.rmtree(empty)


_NO_TORCH = """
import sys
sys.modules["torch"] = None        # any `import torch` now raises ImportError
sys.modules["captum"] = None
from pipelines.cli import app
app(sys.argv[1:])
"""


def test_the_report_command_imports_no_torch(study_copy: Path, tmp_path: Path) -> None:
    """``datakit report`` reads logs and JSON only: with torch unimportable it still writes every section."""
    import subprocess
    import sys

    run_dir = study_copy / "eval" / "runs" / "brn-conv"       # an ablation table beside the run (datakit ablate's)
    values = {p: {h: {"eta": 0.3, "dpn_latent": 0.1} for h in ("short", "long")} for p in ("left", "right")}
    (run_dir / "ablation-val.json").write_text(json.dumps({
        "format": "datakit-ablation", "version": 1, "run": str(run_dir), "combo": "dpn+brn", "merge": "conv",
        "split": "val", "embeddings": ["dpn_latent", "eta"], "values": values, "counts": {"left": 3, "right": 2},
        "ranking": {"left": ["eta", "dpn_latent"]}}))
    out = tmp_path / "r.html"
    done = subprocess.run([sys.executable, "-c", _NO_TORCH, "report", str(study_copy), "--out", str(out),
                           "--sample-frames", "1"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr + done.stdout
    html = out.read_text()
    assert 'id="data-ablation"' in html and 'id="data-closed-loop"' in html and 'id="data-dataset"' in html


def test_a_dpn_trained_without_some_heads_says_which_and_why(tmp_path: Path) -> None:
    from pipelines.common.rundir import RUN_FORMAT

    root = tmp_path / "study"
    run_dir = root / "runs" / "dpn"
    run_dir.mkdir(parents=True)
    (run_dir / "config.json").write_text(json.dumps({"format": RUN_FORMAT, "stage": "train-dpn",
                                                     "config": {"heads": ["seg"]}}))
    (run_dir / "summary.json").write_text(json.dumps({"steps": 4, "epochs": 1, "stopped": "epochs", "seconds": 1.0,
                                                      "final": {"val": {"total": 1.0}}, "best": {"step": 4}}))
    (root / "study.json").write_text(json.dumps({"stages": {"train-dpn": {
        "note": "train-dpn: 4 steps; heads left out: lead (no label in the dataset), "
                "light (no label in the dataset)"}}}))
    out = tmp_path / "r.html"
    run(ReportConfig(root=root, out=out, n_boot=10))
    html = out.read_text()
    assert "runs/dpn: trained heads seg; not trained: lead, light" in html
    assert "the study left them out: lead (no label in the dataset), light (no label in the dataset)" in html
