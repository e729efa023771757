"""train-apn on the training core: a self-contained run (the whole ensemble, sources recorded), the same
outputs from images and from caches, the frozen-BRN fast path with no image read, a warm start, and the
command's one-line errors for a foreign, missing or truncated cache and a checkpoint of another network."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import torch
from typer.testing import CliRunner

from datakit.load import Loader
from pipelines.cache import FIELDS
from pipelines.cli import app
from pipelines.common.checkpoint import load_network, tensor_digest
from pipelines.common.rundir import RunDir, read_metrics
from pipelines.common.waypoint_metrics import GROUPS, METRICS
from pipelines.train.apn import APNStage, TrainAPNConfig, run as run_apn
from tests.pipelines.conftest import APN_SIZE, apn_options, tiny_apn, tiny_brn


def test_a_policy_run_is_self_contained_and_records_its_sources(policy_sources, policy_run) -> None:
    src = policy_sources
    doc = json.loads(RunDir(policy_run).config.read_text())
    assert doc["stage"] == "train-apn"
    cfg = doc["config"]
    sources = cfg["sources"]
    for model, run, cache in (("mpn", src.mpn, src.mpn_cache), ("dpn", src.dpn, src.dpn_cache)):
        _, frozen, _ = load_network(run)
        assert sources[model]["run"] == str(run.resolve())
        assert sources[model]["weights"] == tensor_digest(frozen.state_dict())
        assert sources[model]["cache"] == f"cache/{cache.name}"
        assert sources[model]["cache_key"] == json.loads((cache / "manifest.json").read_text())["key"]
    assert sources["mpn"]["window"] == {"history": 2, "frame_skip": 2} == sources["window"]
    assert sources["brn"] == {"mode": "trained"} and cfg["frame_skip"] == 2
    assert cfg["model"]["use_mpn"] and cfg["model"]["apn"]["speed_head"]
    name, ens, _ = load_network(policy_run)                     # the policy, from its run directory alone
    assert name == "ensemble" and ens.frozen == ("mpn", "dpn")
    for model in ("mpn", "dpn"):
        assert tensor_digest(getattr(ens, model).state_dict()) == sources[model]["weights"]
    val = [r for r in read_metrics(RunDir(policy_run).metrics) if r["split"] == "val"]
    assert [r["step"] for r in val] == [9, 18]
    flat = {m if g == "all" else f"{g}.{m}" for g in GROUPS for m in METRICS}
    assert flat <= set(val[-1]) and {"total", "waypoint", "speed"} <= set(val[-1])
    # the val episode is short, but its route goes on: lane-centre targets reach 10 m on every frame
    assert val[-1]["n"] == 24 and val[-1]["follow.n"] == 24 and val[-1]["w10_n"] == 24 and val[-1]["w10_l1"] > 0
    assert "branches" in val[-1]                                  # every branch supervised
    summary = json.loads(RunDir(policy_run).summary.read_text())
    assert summary["network"] == "ensemble" and summary["steps"] == 18


def test_the_ensemble_gives_the_same_outputs_from_images_and_from_caches(policy_sources, policy_run) -> None:
    src = policy_sources
    _, ens, stage_cfg = load_network(policy_run)
    stage = APNStage(TrainAPNConfig.from_dict({k: v for k, v in stage_cfg.items() if k not in ("model", "sources")}))
    stage.check_data()                                          # opens the caches the run was trained on
    cached = Loader(stage.loader_config("val", training=False), side=stage.side_data("val"))
    from pipelines.common.adapter import policy_inputs, policy_loader_config

    window = stage_cfg["sources"]["window"]
    images = Loader(policy_loader_config(str(src.dataset), "val", APN_SIZE, history=window["history"],
                                         frame_skip=window["frame_skip"], pad_history=True, batch_size=8,
                                         shuffle=False))
    with torch.no_grad():
        for a, b in zip(cached, images):
            assert a["key"] == b["key"]
            x = stage.inputs(a)
            from_cache = ens({k: x[k] for k in ("images", *FIELDS["mpn"], *FIELDS["dpn"])}, None, x["command"])
            y = policy_inputs(b)
            from_images = ens(y["images"], y["ego"], y["command"])       # every network runs, as in closed loop
            for key in ("latent_t", "latent_next", "dpn_latent"):
                torch.testing.assert_close(from_cache[key], from_images[key], rtol=1e-3, atol=1e-4)
            torch.testing.assert_close(from_cache["waypoints"], from_images["waypoints"], rtol=1e-3, atol=1e-3)
            torch.testing.assert_close(from_cache["eta"], from_images["eta"], rtol=0, atol=0)   # the same BRN input


def test_a_frozen_brn_trains_merge_and_apn_from_cached_vectors_only(policy_sources, brn_run, tmp_path: Path,
                                                                    monkeypatch) -> None:
    src = policy_sources
    read: list[tuple] = []
    real = Loader.__init__
    monkeypatch.setattr(Loader, "__init__", lambda self, cfg, side=None: read.append(cfg.cameras) or
                        real(self, cfg, side))
    out = tmp_path / "frozen"
    summary = run_apn(TrainAPNConfig(train=apn_options(src.dataset, out, max_steps=3), combo="dpn+brn",
                                     merge="convex", freeze_brn=str(brn_run), apn=tiny_apn()))
    assert summary.steps == 3 and read == [(), ()]             # train and val loaders: no camera at all
    _, brn_policy, _ = load_network(brn_run)
    _, ens, cfg = load_network(out, "latest")
    assert ens.cfg.freeze_brn and ens.frozen == ("dpn", "brn")
    assert tensor_digest(ens.brn.state_dict()) == tensor_digest(brn_policy.brn.state_dict())   # untouched
    assert cfg["sources"]["brn"]["mode"] == "frozen" and cfg["sources"]["brn"]["cache"].startswith("cache/brn-")
    trainer = torch.load(out / "checkpoints" / "step-0000003" / "trainer.pt", weights_only=True)
    optimised = sum(p.numel() for g in trainer["optimizer"]["state"].values() for p in [g["exp_avg"]])
    assert optimised == sum(p.numel() for p in ens.trainable_parameters())
    assert optimised == sum(p.numel() for m in (ens.merge, ens.apn) for p in m.parameters())


def test_init_brn_warm_starts_the_brn(policy_sources, brn_run, tmp_path: Path) -> None:
    stage = APNStage(TrainAPNConfig(train=apn_options(policy_sources.dataset, tmp_path / "warm"), combo="dpn+brn",
                                    init_brn=str(brn_run), apn=tiny_apn()))
    stage.check_data()
    _, brn_policy, _ = load_network(brn_run)
    ens = stage.build_model()
    assert tensor_digest(ens.brn.state_dict()) == tensor_digest(brn_policy.brn.state_dict())
    assert stage.cfg.sources["brn"]["mode"] == "init" and not ens.cfg.freeze_brn
    assert any(p.requires_grad for p in ens.brn.parameters())


def _error(result) -> str:
    assert result.exit_code == 1, (result.exit_code, result.output)
    lines = [line for line in result.output.splitlines() if line.startswith("error: ")]
    assert len(lines) == 1 and "Traceback" not in result.output, result.output
    return lines[0]


def test_bad_caches_and_checkpoints_are_one_line_errors(policy_sources, no_seg_dataset, tmp_path: Path) -> None:
    src = policy_sources
    fast = ["--size", str(APN_SIZE), "-b", "8", "-j", "0", "--threads", "1", "--no-progress", "--max-steps", "1",
            "--brn-stem", "8", "--brn-widths", "16,32,64,128"]

    def train(*args: object) -> str:
        return _error(CliRunner().invoke(app, ["train-apn", *map(str, args), *fast]))

    line = train(no_seg_dataset, "--out", tmp_path / "r1", "--combo", "dpn+brn", "--dpn-cache", src.dpn_cache)
    assert "stale cache" in line and "the cache was made from another dataset" in line
    broken = tmp_path / "broken"
    shutil.copytree(src.dpn_cache, broken)
    victim = sorted(broken.glob("train-*.dpn_latent.npy"))[1]
    data = victim.read_bytes()
    victim.write_bytes(data[:-10])
    line = train(src.dataset, "--out", tmp_path / "r2", "--combo", "dpn+brn", "--dpn-cache", broken)
    assert f"{victim.name}: truncated: {len(data) - 10} of {len(data)} bytes (listed in manifest.json)" in line
    victim.unlink()
    line = train(src.dataset, "--out", tmp_path / "r3", "--combo", "dpn+brn", "--dpn-cache", broken)
    assert f"{victim.name}: missing (listed in manifest.json with" in line
    line = train(src.dataset, "--out", tmp_path / "r4", "--combo", "mpn+brn", "--mpn", src.dpn)
    assert "holds a dpn network; --model mpn needs a train-mpn run" in line
    line = _error(CliRunner().invoke(app, ["train-apn", str(src.dataset), "--out", str(tmp_path / "r5"),
                                           "--combo", "dpn+brn", *fast[2:], "--size", "16"]))
    assert "preprocessing: resize [32, 32] → [16, 16]" in line
    assert not any((tmp_path / f"r{i}").exists() for i in range(1, 6))        # refused before writing anything


def _rank_main(rank: int, world: int, port: int, dataset: str, dpn: str, out: str) -> None:
    import os

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    digests: list[str] = []
    run_apn(TrainAPNConfig(train=apn_options(Path(dataset), Path(out), max_steps=3, batch_size=4), combo="dpn+brn",
                           dpn=dpn, brn=tiny_brn(), apn=tiny_apn()),
            on_step=lambda step, net: digests.append(tensor_digest(net.state_dict())))
    Path(out, f"digests-rank{rank}.json.tmp").write_text(json.dumps(digests))


def test_two_gloo_ranks_train_the_policy_in_step(policy_sources, tmp_path: Path) -> None:
    import socket

    import torch.multiprocessing as mp

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "ddp"
    mp.spawn(_rank_main, args=(2, port, str(policy_sources.dataset), str(policy_sources.dpn), str(out)), nprocs=2,
             join=True)
    ranks = [json.loads((out / f"digests-rank{r}.json.tmp").read_text()) for r in (0, 1)]
    assert len(ranks[0]) == 3 and ranks[0] == ranks[1]          # identical weights, the frozen DPN's included
    _, ens, cfg = load_network(out, "latest")
    assert tensor_digest(ens.dpn.state_dict()) == cfg["sources"]["dpn"]["weights"]   # frozen under DDP too
