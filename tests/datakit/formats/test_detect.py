"""Format auto-detection: each layout is recognised, the reason is reported, failures list what was looked for."""

from __future__ import annotations

from pathlib import Path

import pytest

from datakit.errors import ConfigError, FormatDetectionError, InputNotFoundError
from datakit.formats.collector import CollectorConfig, CollectorReader
from datakit.formats.detect import FORMATS, detect_format, make_reader
from datakit.formats.native import NativeReader
from datakit.formats.transfuser import TransfuserReader
from tests.datakit.factories import write_native_episode
from tests.datakit.formats.writers import (
    CollectorSample,
    collector_record,
    write_collector_shard,
    write_transfuser_route,
)


def _collector(root: Path) -> None:
    samples = [CollectorSample(t, collector_record(t, 0.5 * t, 0.0, 0.0, 5.0)) for t in (0, 3, 6)]
    write_collector_shard(root / "Town01_ClearNoon_normal_000000.tar", samples, gzip_compress=True)


def test_registry_lists_the_three_formats() -> None:
    assert FORMATS == ("native", "collector", "transfuser")
    assert isinstance(make_reader("collector", CollectorConfig(jump_m=5.0)), CollectorReader)
    assert make_reader("collector", CollectorConfig(jump_m=5.0)).config.jump_m == 5.0
    with pytest.raises(ConfigError, match="format must be one of auto, native, collector, transfuser, got 'hdf5'"):
        make_reader("hdf5")
    with pytest.raises(ConfigError, match="format 'native' takes no config, got CollectorConfig"):
        make_reader("native", CollectorConfig())


@pytest.mark.parametrize("layout, expected, reader_type, says", [
    ("native", "native", NativeReader, "episode folder"),
    ("collector", "collector", CollectorReader, "1 gzip-compressed"),
    ("transfuser", "transfuser", TransfuserReader, "measurements/NNNN.json[.gz] and no episode.json"),
])
def test_auto_detects_each_layout(tmp_path: Path, layout: str, expected: str, reader_type: type, says: str) -> None:
    if layout == "native":
        write_native_episode(tmp_path, "ep0", frames=2, size=16)
    elif layout == "collector":
        _collector(tmp_path)
    else:
        write_transfuser_route(tmp_path / "route0", 2)
    reader, d = detect_format(tmp_path)
    assert isinstance(reader, reader_type) and d.format == expected and d.matched
    assert d.reason.startswith(f"auto-detected {expected}: ") and says in d.reason
    assert "ruled out" in d.reason
    reader2, d2 = detect_format(tmp_path, expected)
    assert isinstance(reader2, reader_type) and d2.reason.startswith(f"--format {expected}: ")


def test_nothing_recognised_lists_what_was_looked_for(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(FormatDetectionError) as e:
        detect_format(tmp_path)
    msg = str(e.value)
    assert "no raw-log format recognised" in msg
    assert "native: no episode.json or measurements/" in msg
    assert "collector: no {Town}_{Weather}_{behavior}_{NNNNNN}.tar shard found" in msg
    assert "transfuser: no route folder with measurements/" in msg
    assert "Pass --format" in msg


def test_mixed_root_is_refused(tmp_path: Path) -> None:
    write_native_episode(tmp_path, "ep0", frames=2, size=16)
    _collector(tmp_path)
    with pytest.raises(FormatDetectionError, match="several formats match .*native.*collector.*pass --format"):
        detect_format(tmp_path)


def test_requested_format_that_does_not_match(tmp_path: Path) -> None:
    write_transfuser_route(tmp_path / "route0", 2)
    with pytest.raises(FormatDetectionError, match="--format collector given, but no .*tar shard found"):
        detect_format(tmp_path, "collector")


def test_missing_root(tmp_path: Path) -> None:
    with pytest.raises(InputNotFoundError, match="raw-log folder not found"):
        detect_format(tmp_path / "nope")


def test_configs_reach_the_chosen_reader(tmp_path: Path) -> None:
    _collector(tmp_path)
    reader, _ = detect_format(tmp_path, configs={"collector": CollectorConfig(rotate_images=180)})
    assert reader.config.rotate_images == 180


def test_reader_config_from_options() -> None:
    from datakit.formats.detect import reader_config

    assert reader_config("collector", {"rotate_images": 90}).rotate_images == 90
    assert reader_config("native", {}) is None
    with pytest.raises(ConfigError, match="collector has no option rotate"):
        reader_config("collector", {"rotate": 90})
    with pytest.raises(ConfigError, match="format 'native' takes none, got jump_m"):
        reader_config("native", {"jump_m": 3.0})
    with pytest.raises(ConfigError, match="rotate_images must be 0, 90, 180 or 270"):
        reader_config("collector", {"rotate_images": 45})


def test_build_reader_refuses_options_of_another_format() -> None:
    from datakit.formats.detect import build_reader

    assert build_reader("collector", {"collector": {"jump_m": 7.0}}).config.jump_m == 7.0
    assert isinstance(build_reader("native", {}), NativeReader)
    with pytest.raises(ConfigError, match="reader options for collector given, but the input is read as transfuser"):
        build_reader("transfuser", {"collector": {"rotate_images": 90}})


# ---- a damaged native episode among many: decided by the majority -----------------

def test_one_native_folder_without_episode_json_is_an_outlier_not_a_refusal(tmp_path: Path) -> None:
    import json

    from datakit.ingest import IngestConfig, ingest

    raw = tmp_path / "raw"
    for e in range(10):
        write_native_episode(raw, f"ep_{e:04d}", frames=3, size=16, seed=e)
    (raw / "ep_0004" / "episode.json").unlink()                 # lost: the folder now looks like a route
    reader, d = detect_format(raw)
    assert isinstance(reader, NativeReader)
    assert "1 folder(s) look like transfuser among 9 native episodes" in d.reason and "ep_0004" in d.reason
    out = tmp_path / "dataset"
    summary = ingest(IngestConfig(raw=raw, out=out, format="auto", val_fraction=0.0, fsync=False))
    assert (summary.frames_ingested, summary.frames_quarantined, summary.episodes_quarantined) == (27, 3, 1)
    (rec,) = [json.loads(x) for x in (out / "quarantine.jsonl").read_text().splitlines()]
    assert rec["episode"] == "ep_0004" and rec["frame"] is None and rec["frames"] == 3
    assert rec["reason"].startswith("ep_0004: looks like transfuser among native episodes "
                                    "(measurements/ but no episode.json); episode.json: missing")


def test_a_genuinely_mixed_root_is_still_refused(tmp_path: Path) -> None:
    for e in range(3):
        write_native_episode(tmp_path, f"ep_{e}", frames=2, size=16, seed=e)
    for r in range(2):
        write_transfuser_route(tmp_path / f"route_{r}", 2, cameras=("rgb_front",), extra_folders=())
    with pytest.raises(FormatDetectionError, match=r"several formats match .* genuinely mixed \(more than 1 of the 5 "
                                                   r"folders of the minority format\)"):
        detect_format(tmp_path)
