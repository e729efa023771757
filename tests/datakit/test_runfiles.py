"""datakit.runfiles: run files read back bounded and checked field by field; paths inside them confined (issue 20)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from datakit.errors import CheckpointError, DatakitError, InputNotFoundError, RunFileError
from datakit.runfiles import (
    NAME,
    Bool,
    Enum,
    Int,
    List,
    Map,
    Num,
    Obj,
    Opt,
    Str,
    check,
    inside,
    problems_of,
    read_lines,
    read_record,
)
from tests.datakit.hostile import json_values

SUMMARY = Obj({"steps": Int(0), "stopped": Str(), "best": Obj(optional={"val_loss": Opt(Num())})},
              {"done": Bool(), "kind": Enum(("a", "b")), "runs": List(Obj({"dir": NAME})), "m": Map(Num())})


def test_specs_name_every_bad_field() -> None:
    doc = {"steps": "7", "best": {"val_loss": float("nan")}, "kind": "c", "runs": [{"dir": "ok"}, {"dir": "../x"}],
           "m": {"a": 1, "b": True}, "done": 1}
    found = problems_of(doc, SUMMARY)
    assert "steps must be an integer ≥ 0, got '7'" in found
    assert "stopped is missing" in found
    assert "best.val_loss must be a finite number, got nan" in found
    assert "kind must be one of 'a', 'b', got 'c'" in found
    assert any(p.startswith("runs[1].dir must be a plain name") for p in found)
    assert "m.b must be a finite number, got True" in found and "done must be true or false, got 1" in found
    assert problems_of({"steps": 3, "stopped": "epochs", "best": {}}, SUMMARY) == []
    assert problems_of([], SUMMARY) == ["the document must be an object, got []"]


def test_check_is_one_line_naming_the_file(tmp_path: Path) -> None:
    with pytest.raises(RunFileError, match=r"^RUN/summary\.json: stopped is missing; best is missing; steps must be an "
                                           r"integer ≥ 0, got -1 \(damaged or edited\? rerun the step that writes "
                                           r"it\)$"):
        check({"steps": -1}, SUMMARY, "RUN/summary.json", RunFileError)


@pytest.mark.parametrize("text, message", [
    ('{"steps": 1, "stopped": "x"', r"not valid JSON"),                          # torn
    ('{"steps": NaN, "stopped": "x"}', r"holds NaN, which datakit never writes"),
    ('[' * 200 + ']' * 200, r"nests deeper than max_json_depth"),
    ('{"steps": 1e999, "stopped": "x"}', r"holds Infinity|steps must be"),
    ('{"steps": "1", "stopped": "x"}', r"steps must be an integer"),
    ('{"steps": 123456789012345678901234567890, "stopped": "x"}', r"integer beyond 64 bits"),
    ("\udcff", r"not UTF-8|not valid JSON"),
])
def test_a_damaged_record_is_one_line(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "summary.json"
    path.write_bytes(text.encode("utf-8", "surrogateescape"))
    with pytest.raises(RunFileError, match=message) as e:
        read_record(path, "the run's summary", SUMMARY, RunFileError)
    assert str(path) in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("make", ["fifo", "folder", "missing", "huge"])
def test_only_regular_files_of_bounded_size_are_read(tmp_path: Path, make: str) -> None:
    path = tmp_path / "config.json"
    if make == "fifo":
        os.mkfifo(path)                  # a reader waiting on it would hang forever
    elif make == "folder":
        path.mkdir()
    elif make == "huge":
        with open(path, "wb") as f:
            f.truncate(33 * 2**20)       # sparse: more than max_json_bytes, nothing read
    error = InputNotFoundError if make == "missing" else CheckpointError
    with pytest.raises(error, match=r"not a regular file|missing|larger than max_json_bytes"):
        read_record(path, "the run's config", error=CheckpointError)
    if make == "fifo":
        with pytest.raises(CheckpointError, match="not a regular file"):
            read_lines(path, "the metrics log", error=CheckpointError)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(value=json_values)
def test_any_json_value_is_accepted_or_refused_in_one_line(tmp_path: Path, value: object) -> None:
    path = tmp_path / "summary.json"
    path.write_text(json.dumps(value))
    try:
        doc = read_record(path, "the run's summary", SUMMARY, RunFileError)
    except RunFileError as e:
        assert str(e).startswith(str(path)) and "\n" not in str(e)
    else:
        assert problems_of(doc, SUMMARY) == []


def test_lines_skip_a_torn_tail_and_name_any_other_bad_line(tmp_path: Path) -> None:
    path = tmp_path / "metrics.jsonl"
    line = Obj({"split": Enum(("train", "val")), "step": Int(0)})
    path.write_text('{"split": "train", "step": 1}\n\n{"split": "val", "step": 1}\n{"split": "tra')
    assert [n for n, _ in read_lines(path, "the metrics log", line, RunFileError)] == [1, 3]
    path.write_text('{"split": "train", "step": 1}\n[]\n{"split": "train", "step": 2}\n')
    with pytest.raises(RunFileError, match=r"metrics\.jsonl:2: the document must be an object, got \[\]"):
        read_lines(path, "the metrics log", line, RunFileError)
    path.write_text('{"split": "train", "step": 1}\n{"split": "tr\n{"split": "train", "step": 2}\n')
    with pytest.raises(RunFileError, match=r"metrics\.jsonl:2: not valid JSON"):
        read_lines(path, "the metrics log", line, RunFileError)
    path.write_text('{"split": "train", "step": NaN}\n')            # the torn tail rule is for a missing newline only
    with pytest.raises(RunFileError, match=r"metrics\.jsonl:1: .*NaN"):
        read_lines(path, "the metrics log", line, RunFileError)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(tail=st.binary(max_size=64))
def test_any_bytes_appended_to_a_log_read_or_refused_in_one_line(tmp_path: Path, tail: bytes) -> None:
    path = tmp_path / "metrics.jsonl"
    path.write_bytes(b'{"split": "train", "step": 1}\n' + tail)
    try:
        lines = read_lines(path, "the metrics log", Obj({"step": Int(0)}), RunFileError)
    except RunFileError as e:
        assert str(path) in str(e) and "\n" not in str(e)
    else:
        assert lines[0] == (1, {"split": "train", "step": 1})


# ---- paths inside run files --------------------------------------------------------------------

@pytest.mark.parametrize("name", ["/etc/passwd", "../victim", "a/../../victim", "a//b", "./a", "a\\b", "", 7,
                                  None, ["a"], "a\x00b"])
def test_inside_refuses_what_is_not_a_path_below_the_folder(tmp_path: Path, name: object) -> None:
    with pytest.raises(RunFileError, match=r"grid\.json: runs\[0\]\.dir: .* is not a path inside"):
        inside(tmp_path, name, "grid.json: runs[0].dir", RunFileError)


def test_inside_follows_links_and_checks_names(tmp_path: Path) -> None:
    (tmp_path / "grid").mkdir()
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "grid" / "run").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(RunFileError, match="leads to .*elsewhere through a symbolic link"):
        inside(tmp_path / "grid", "run", "grid.json: runs[0].dir", RunFileError)
    assert inside(tmp_path / "grid", "a/b", "x") == tmp_path / "grid" / "a" / "b"
    with pytest.raises(RunFileError, match="must be a plain name"):
        inside(tmp_path / "grid", "a/b", "grid.json: runs[0].dir", RunFileError, spec=NAME)
    assert inside(tmp_path / "grid", "mpn src=x", "x", spec=NAME).name == "mpn src=x"


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=st.one_of(st.text(max_size=12), st.lists(st.sampled_from(["..", ".", "", "a", "b", "/"]),
                                                       max_size=5).map("/".join)))
def test_inside_never_leads_out(tmp_path: Path, name: str) -> None:
    base = tmp_path / "base"
    try:
        target = inside(base, name, "f: x", RunFileError)
    except DatakitError:
        return
    assert base.resolve() in target.resolve().parents
