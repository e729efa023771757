"""datakit study: the micro preset runs every stage end to end, a killed study continues, options are fixed."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from datakit.errors import ConfigError, DatakitError
from pipelines.cli import app
from pipelines.study import StudyConfig, run
from pipelines.study.presets import PRESETS
from pipelines.study.runner import stages


class _Killed(DatakitError):
    """Stands for a kill in the middle of a stage."""


def test_presets_document_their_sizes() -> None:
    assert list(PRESETS) == ["micro", "tiny", "small", "paper"]
    paper = PRESETS["paper"]
    assert (paper.size, paper.routes, paper.route_length_m, paper.traffic, paper.seeds) == (256, 15, 650.0, 20, 3)
    with pytest.raises(ConfigError, match="--preset: expected one of micro, tiny, small, paper"):
        StudyConfig(out="x", preset="huge")


def test_micro_study_runs_every_stage_is_resumable_and_fixed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import pipelines.study.runner as runner

    out = tmp_path / "study"
    real_grid = runner._Study.grid
    micro = stages(PRESETS["micro"])
    assert micro[4:6] == ("grid", "dagger-1")                  # one on-policy round after the first grid

    def killed_grid(self, round_=0):              # the grid stage dies after its caches and first run
        raise _Killed(f"killed in the grid of round {round_}")
    monkeypatch.setattr(runner._Study, "grid", killed_grid)
    with pytest.raises(_Killed):
        run(StudyConfig(out=str(out), preset="micro", workers=1, brn_frames=3))
    doc = json.loads((out / "study.json").read_text())
    assert [doc["stages"][s]["status"] for s in micro[:5]] == ["done"] * 4 + ["running"]
    expert_time = (out / "raw" / "synth_s0_e0000").stat().st_mtime_ns
    expert_episodes = list(json.loads((out / "dataset" / "index.json").read_text())["episodes"])

    def killed_round(self, round_=0):             # round 0's grid trains; round 1 dies in its grid
        if round_:
            raise _Killed("killed in the round's grid")
        return real_grid(self, round_)
    monkeypatch.setattr(runner._Study, "grid", killed_round)
    with pytest.raises(_Killed):
        run(StudyConfig(out=str(out), preset="micro", workers=1, brn_frames=3))
    doc = json.loads((out / "study.json").read_text())
    dagger = doc["stages"]["dagger-1"]
    assert dagger["status"] == "running" and dagger["steps"] == ["collect", "ingest"]
    collected = out / "raw" / "synth_s0_r1_e0000"
    round_time = collected.stat().st_mtime_ns
    episode = json.loads((collected / "episode.json").read_text())
    assert episode["agent"] == "policy" and episode["synth"]["driver"]["dagger_round"] == 1
    first = json.loads((collected / "measurements" / "000000.json").read_text())
    assert first["driver"] in ("policy", "expert") and first["target_speed"] >= 0
    index = json.loads((out / "dataset" / "index.json").read_text())
    assert index["episodes"]["synth_s0_r1_e0000"]["split"] == "train"          # on-policy data: always train
    appended = list(index["episodes"])                                       # the round appended after them
    assert appended[:len(expert_episodes)] == expert_episodes and "synth_s0_r1_e0000" in appended
    monkeypatch.setattr(runner._Study, "grid", real_grid)

    summary = run(StudyConfig(out=str(out), preset="micro", workers=2, brn_frames=3))   # drive folders side by side
    assert summary.skipped == ["synth", "ingest", "train-mpn", "train-dpn", "grid"]        # not redone
    assert (out / "raw" / "synth_s0_e0000").stat().st_mtime_ns == expert_time
    assert collected.stat().st_mtime_ns == round_time                                   # nor the round's collection
    assert all(s["status"] == "done" for s in summary.stages.values())
    policies = out / "runs" / "policies-r1"                                              # the last round's grid
    assert json.loads((policies / "grid.json").read_text())["config"]["warm"] == str(out / "runs" / "policies")
    assert json.loads((policies / "grid.json").read_text())["runs"][1]["name"] == "mpn+dpn+brn-conv-s1337"
    assert (policies / "mpn+dpn+brn-conv-s1337" / "eval-val.json").exists()
    for name in ("brn-s1337", "mpn+dpn+brn-conv-s1337"):      # the paper's 3-frame BRN through the whole chain
        assert json.loads((policies / name / "config.json").read_text())["config"]["brn"]["frames"] == 3
        assert any((out / "drive" / "s0" / name).iterdir())                      # and drove
    assert (policies / "mpn+dpn+brn-conv-s1337" / "ablation-val.json").exists()
    results = json.loads((out / "results.json").read_text())
    cells = [r["cell"] for r in results["closed_loop"]["rows"]]
    assert cells[:2] == ["autopilot", "straight"]                                   # baselines first, every cell,
    assert set(cells[2:]) == {"brn", "mpn+dpn+brn · conv", "brn-s1337-r0"}          # and round 1's driver
    by_cell = {r["cell"]: r for r in results["closed_loop"]["rows"]}
    assert by_cell["mpn+dpn+brn · conv"]["paper"]["rc_pct"] == 98.85
    # the speed-head column drives the policies alone (the baselines' speeds are the same in both protocols)
    assert [r["cell"] for r in results["closed_loop_speed_head"]["rows"]] == ["brn", "mpn+dpn+brn · conv"]
    (dagger,) = results["dagger"]
    assert dagger["round"] == 1 and dagger["driver_name"] == "brn-s1337-r0" and dagger["driver_rc_pct"] is not None
    assert 0 <= dagger["policy_share"] <= 1 and dagger["takeovers_per_km"] >= 0
    assert results["best"] in ("brn", "mpn+dpn+brn · conv")
    markdown = (out / "results.md").read_text()
    assert "On-policy rounds" in markdown and "RC % speed head" in markdown
    places = {"left turn", "right turn", "straight over a junction", "bend", "road"}
    ended = {r["cell"]: r for r in results["closed_loop"]["rows"]}
    for row in ended.values():                               # every run that missed the goal, placed on its route
        assert sum(n for where in row["ends_by_place"].values() for n in where.values()) == \
            row["n"] - row["ends"].get("goal", 0)
        assert all(set(where) <= places for where in row["ends_by_place"].values())
    assert "Where the runs that did not reach the goal ended" in markdown
    mpn_summary = json.loads((out / "runs" / "mpn" / "summary.json").read_text())   # the checkpoint frozen later
    assert results["perception"]["mpn"]["step"] == (mpn_summary["best"] or mpn_summary["final"])["step"]
    assert {"lead_acc", "lead_majority", "light_acc", "light_majority"} <= set(results["perception"]["dpn"])
    assert "copy the last frame" in markdown and "majority class" in markdown
    report = (out / "report.html").read_text()
    for section in ("dataset", "training", "grid", "closed-loop", "ablation", "provenance"):
        assert f'id="{section}"' in report
    assert 'id="grid-dagger"' in report and "takeovers / km" in report and ">brn-s1337-r0<" in report
    assert 'id="grid-perception"' in report and "copy the last frame" in report and "majority class" in report
    assert "http://" not in report and "https://" not in report
    assert "<details open><summary>runs/mpn (train-mpn)</summary>" in report          # curves shown open
    assert report.count('<video controls') >= 1 and 'src="data:video/mp4;base64,' in report   # the recorded policy

    again = run(StudyConfig(out=str(out), preset="micro", workers=1, brn_frames=3))   # finished: nothing to do
    assert again.skipped == list(micro)
    with pytest.raises(ConfigError, match="holds a study with other options \\(preset, sizes\\)"):
        run(StudyConfig(out=str(out), preset="tiny", brn_frames=3))
    with pytest.raises(ConfigError, match="--brn-frames: expected 1..3"):
        StudyConfig(out=str(out), preset="micro", brn_frames=4)


def test_mpn_and_dpn_train_side_by_side_as_they_do_one_after_the_other(tmp_path: Path,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    import pipelines.study.runner as runner
    from pipelines.common.checkpoint import load_network, tensor_digest

    def stop(self, round_=0):
        raise _Killed("stopped before the grid")
    monkeypatch.setattr(runner._Study, "grid", stop)
    digests = {}
    for name, side in (("apart", {}), ("beside", dict(runner.SIDE_BY_SIDE))):
        monkeypatch.setattr(runner, "SIDE_BY_SIDE", side)
        out = tmp_path / name
        shown: list[str] = []
        with pytest.raises(_Killed):
            run(StudyConfig(out=str(out), preset="micro", workers=2),
                progress=lambda stage, _shown=shown, **_: _shown.append(stage))
        assert ("train-mpn + train-dpn" in shown) == (name == "beside")          # the pair ran together, or not
        doc = json.loads((out / "study.json").read_text())
        states = {s: doc["stages"][s] for s in ("train-mpn", "train-dpn")}
        assert all(st["status"] == "done" and st["seconds"] > 0 and "train-" in st["note"] for st in states.values())
        digests[name] = {net: tensor_digest(load_network(out / "runs" / net)[1].state_dict()) for net in ("mpn", "dpn")}
    assert digests["beside"] == digests["apart"]


def test_study_from_an_existing_dataset_skips_driving(tiny_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "study"
    before = sorted(p.relative_to(tiny_dataset).as_posix() for p in tiny_dataset.rglob("*"))
    result = CliRunner().invoke(app, ["study", "--out", str(out), "--preset", "micro", "--dataset",
                                      str(tiny_dataset), "-j", "1", "--no-progress"])
    assert result.exit_code == 0, result.output
    assert sorted(p.relative_to(tiny_dataset).as_posix() for p in tiny_dataset.rglob("*")) == before  # only read
    assert {"mpn", "dpn"} <= {p.name for p in (out / "cache").iterdir()}          # the caches: under the study
    doc = json.loads((out / "study.json").read_text())
    assert doc["stages"]["synth"]["note"] == "skipped: --dataset given"
    assert doc["stages"]["drive"]["note"].startswith("skipped: closed-loop driving needs")
    assert doc["stages"]["dagger-1"]["note"].startswith("skipped: --dataset given")
    assert json.loads((out / "results.json").read_text())["closed_loop"] is None
    assert result.stdout.strip().splitlines()[-1].endswith(str(out / "report.html"))
    inside = CliRunner().invoke(app, ["study", "--out", str(tiny_dataset / "study"), "--preset", "micro",
                                      "--dataset", str(tiny_dataset)])
    assert inside.exit_code == 1 and "lies inside the dataset" in inside.stderr
