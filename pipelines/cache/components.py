"""What a cache of frozen-network vectors is keyed by, computed in one place for the writer and every reader.

A cache holds the vectors of one frozen network (``docs/embedding-cache.md``):

========  =====================================  =====================================================
model     network (its run)                      fields, (N, D) per shard
========  =====================================  =====================================================
``mpn``   KARNet (``datakit train-mpn``)         ``latent_t`` ℓ_t = E(x_t), ``latent_next`` ℓ_{t+1|t}
``dpn``   DPN (``datakit train-dpn``)            ``dpn_latent`` δ_t
``brn``   the BRN of a BRN-only policy           ``eta`` η_t (for ``train-apn --freeze-brn``)
          (``datakit train-apn --combo brn``)
========  =====================================  =====================================================

The field names are the ensemble's embedding names (``models.EMBEDDINGS``), so a cached vector goes
into ``Ensemble.forward`` under its own name.

:func:`expected_components` is the one function that turns (a frozen network with its window, the
loader's preprocessing, the storage dtype, the dataset's index) into the cache-key components: the
caching stage calls it to write, and train-apn, evaluate and the closed-loop agent call it to read,
so a reader whose inputs differ in any way from the writer's gets a key that differs and a message
naming what changed. :func:`open_frozen_cache` finds and opens the cache a reader needs.

**History at an episode's start** (the one rule, ``docs/embedding-cache.md`` § History rule): a window
whose frames would reach before the first frame of its episode (or of a run of frames after a
quarantined one) repeats that first frame (``LoaderConfig.pad_history=True``), so every frame is the
current frame of exactly one window; the closed-loop agent fills its history buffer the same way.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from torch import nn

from datakit.errors import CheckpointError, ConfigError, InputNotFoundError
from datakit.load import Preprocess
from datakit.media import decoder_identity
from datakit.vectors import VectorStore, open_cache
from datakit.vectors.key import VECTOR_DTYPES, dataset_shards, make_components, preprocess_component
from pipelines.common.adapter import gray
from pipelines.common.checkpoint import WHICH, load_network, read_meta, read_pointer, tensor_digest
from pipelines.common.rundir import RunDir

__all__ = ["MODELS", "FIELDS", "FrozenNetwork", "load_frozen", "frozen_from_ensemble", "policy_window",
           "window_component",
           "expected_components", "open_frozen_cache", "cache_info"]

#: The networks a cache can hold, by the name ``--model`` takes.
MODELS: tuple[str, ...] = ("mpn", "dpn", "brn")
#: Each model's vector fields (the ensemble's embedding names).
FIELDS: dict[str, tuple[str, ...]] = {"mpn": ("latent_t", "latent_next"), "dpn": ("dpn_latent",), "brn": ("eta",)}
_STAGE_OF = {"mpn": "train-mpn", "dpn": "train-dpn", "brn": "train-apn --combo brn"}
_NETWORK_OF = {"mpn": "mpn", "dpn": "dpn", "brn": "ensemble"}


@dataclass(frozen=True)
class FrozenNetwork:
    """A trained network, frozen, with the window it reads: everything that decides its cached vectors.

    Attributes:
        model: ``mpn``, ``dpn`` or ``brn``.
        module: the network in eval mode (``MPN``, ``DPN`` or ``BRN``).
        size: px, side of the square gray frames it reads (its run's ``--size``).
        history: frames per window (MPN: its ``--history``; DPN: 1; BRN: its frame stack).
        frame_skip: logged frames from one window frame to the next.
        run: the run directory it was loaded from (recorded in the manifest, not in the key).
        which: the checkpoint pointer it was loaded from (``best`` or ``latest``).
        step: the checkpoint's step (recorded, not keyed: the weights are).
    """

    model: str
    module: nn.Module
    size: int
    history: int
    frame_skip: int
    run: str = ""
    which: str = "best"
    step: int | None = None

    @property
    def weights(self) -> str:
        """sha256 of the network's tensors (:func:`pipelines.common.checkpoint.tensor_digest`)."""
        return tensor_digest(self.module.state_dict())

    @property
    def fields(self) -> dict[str, int]:
        """Field name → vector width D."""
        dim = (self.module.cfg.embed_dim if self.model == "brn" else self.module.cfg.encoder.latent_dim)
        return {f: int(dim) for f in FIELDS[self.model]}

    @property
    def preprocess(self) -> Preprocess:
        """The preprocessing the network reads with (gray, ``size`` × ``size``)."""
        return gray(self.size)


def _int(cfg: Mapping[str, Any], key: str, default: int, where: Path) -> int:
    value = cfg.get(key, default)
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise CheckpointError(f"{where}: {key} must be an integer ≥ 1, got {value!r}")
    return value


def load_frozen(model: str, run: Path | str, which: str = "best") -> FrozenNetwork:
    """Load the network a cache of ``model`` is made with from its run directory (weights re-hashed from disk).

    ``mpn`` needs a train-mpn run, ``dpn`` a train-dpn run, ``brn`` a train-apn run (its BRN; normally
    the BRN-only policy, ``--combo brn``).

    Raises:
        ConfigError: an unknown model or pointer.
        InputNotFoundError: no run there.
        CheckpointError: a run of another network (named), or a damaged checkpoint.
    """
    if model not in MODELS:
        raise ConfigError(f"--model: expected one of {', '.join(MODELS)}, got {model!r}")
    if which not in WHICH:
        raise ConfigError(f"--which: expected one of {', '.join(WHICH)}, got {which!r}")
    run = Path(run)
    name, net, cfg = load_network(run, which)
    if name != _NETWORK_OF[model]:
        raise CheckpointError(f"{run}: holds a {name} network; --model {model} needs a {_STAGE_OF[model]} run")
    train = cfg.get("train") if isinstance(cfg.get("train"), Mapping) else {}
    where = run / "config.json"
    if "size" not in train:
        raise CheckpointError(f"{where}: no train.size; not a datakit training run")
    size = _int(train, "size", 0, where)
    step = read_meta(read_pointer(RunDir(run), which)).get("step")      # type: ignore[arg-type]
    common = dict(size=size, run=str(run.resolve()), which=which, step=step)
    if model == "mpn":
        return FrozenNetwork("mpn", net, history=_int(cfg, "history", 1, where),
                             frame_skip=_int(cfg, "frame_skip", 1, where),
                             **common)
    if model == "dpn":
        return FrozenNetwork("dpn", net, history=1, frame_skip=1, **common)
    return frozen_from_ensemble(net, cfg, "brn", **common)


def frozen_from_ensemble(ensemble: nn.Module, stage_cfg: Mapping[str, Any], model: str, **info: Any) -> FrozenNetwork:
    """One frozen sub-network of a trained policy (a train-apn run's ``Ensemble``), with its recorded window.

    The policy's run records, for each network it read from a cache, the window that cache was made
    with (``config.json: config.sources.<model>.window``); its BRN reads ``brn.frames`` frames
    ``frame_skip`` apart. So evaluation and the closed-loop agent get the same expected key as the
    cache the policy was trained on, from the policy's own run directory.

    Args:
        ensemble: the ``Ensemble``.
        stage_cfg: the run's stage config (``config.json["config"]``).
        model: ``mpn``, ``dpn`` or ``brn``.
        **info: ``run``, ``which``, ``step``, ``size`` (default: the run's ``train.size``).

    Raises:
        CheckpointError: the policy has no such network.
    """
    module = getattr(ensemble, model, None)
    if module is None:
        raise CheckpointError(f"{info.get('run', 'the policy')}: the policy ({ensemble.cfg.combo}) has no {model}")
    size = info.pop("size", None) or int(stage_cfg.get("train", {}).get("size", 0))
    window = (stage_cfg.get("sources", {}).get(model) or {}).get("window") or {}
    if model == "brn":
        history, skip = ensemble.cfg.brn_frames, int(window.get("frame_skip", stage_cfg.get("frame_skip", 1)))
    elif model == "dpn":
        history, skip = 1, 1
    else:
        if "history" not in window:
            raise CheckpointError(f"{info.get('run', 'the policy')}: config.json records no MPN window "
                                  f"(config.sources.mpn.window); not a train-apn run of this datakit")
        history, skip = int(window["history"]), int(window.get("frame_skip", 1))
    return FrozenNetwork(model, module, size=size, history=history, frame_skip=skip, **info)


def policy_window(stage_cfg: Mapping[str, Any]) -> dict[str, int]:
    """``{"history", "frame_skip"}`` of the image window a train-apn run's policy reads when every network
    runs on images (evaluation from images, the closed-loop agent): the MPN's window with the MPN, else
    the BRN's stack. Read from the run's ``config.json["config"]`` (``sources.window``).

    Raises:
        CheckpointError: the config records no window (not a train-apn run).
    """
    window = (stage_cfg.get("sources") or {}).get("window")
    if not window:
        raise CheckpointError("config.json records no policy window (config.sources.window); not a train-apn run")
    return {"history": int(window["history"]), "frame_skip": int(window["frame_skip"])}


def window_component(net: FrozenNetwork) -> dict[str, Any]:
    """The ``window`` component: frames, spacing, and the history rule at an episode's start (module docstring)."""
    return {"history": net.history, "frame_skip": net.frame_skip, "future": 0, "pad_history": "repeat-first"}


def expected_components(net: FrozenNetwork, preprocess: Preprocess, dtype: str,
                        index: Mapping[str, Any]) -> dict[str, Any]:
    """The cache-key components of ``net``'s vectors as read with ``preprocess`` from a dataset with ``index``.

    The one function both sides call: the caching stage with the network's own preprocessing, a
    reader (train-apn, evaluate, drive) with the preprocessing of its loader — so a policy trained at
    another ``--size`` than the cache was made at is refused with ``preprocessing: resize [128, 128] →
    [64, 64]``.

    Args:
        net: the frozen network with its window.
        preprocess: the loader's preprocessing.
        dtype: storage dtype, ``fp16`` or ``fp32``.
        index: the dataset's parsed ``index.json`` (every shard and its sha256).

    Returns:
        The components (``datakit.vectors.key``): network class and config, weights digest,
        preprocessing fingerprint and options, window, dtype, format version, every shard's sha256.
    """
    if dtype not in VECTOR_DTYPES:
        raise ConfigError(f"--dtype: expected one of {', '.join(VECTOR_DTYPES)}, got {dtype!r}")
    network = {"class": type(net.module).__name__, "config": net.module.cfg.to_dict()}
    return make_components(network=network, weights=net.weights,
                           preprocess=preprocess_component(preprocess.fingerprint(),
                                                           {**preprocess.to_dict(), "decoder": decoder_identity()}),
                           window=window_component(net), dtype=dtype, shards=dataset_shards(index))


def cache_info(net: FrozenNetwork) -> dict[str, Any]:
    """What a manifest records beside the key (``info``): where the checkpoint was, so a reader can re-hash it."""
    return {"model": net.model, "run": net.run, "which": net.which, "step": net.step}


def open_frozen_cache(dataset: Path, model: str, preprocess: Preprocess, dtype: str, index: Mapping[str, Any],
                      run: Path | str | None = None, which: str = "best", cache_dir: Path | str | None = None,
                      net: FrozenNetwork | None = None) -> tuple[VectorStore, FrozenNetwork]:
    """Find, check and open the cache of ``model`` a reader needs; the network it was made with comes too.

    The checkpoint is ``net`` (a policy's own sub-network), or the ``run`` given on the command line,
    or the one recorded in each candidate cache's manifest (``info.run``), re-hashed from disk. The
    expected key is :func:`expected_components` of that network with the reader's ``preprocess`` and
    ``dtype`` and the dataset's current ``index``; the search and the stale-cache message are
    :func:`datakit.vectors.open_cache`'s.

    Raises:
        InputNotFoundError: no cache of ``model`` there (the message says how to make one).
        StaleCacheError: the cache differs from the expected key (each changed component named).
        CacheCorruptError: a listed file is missing or truncated.
        CheckpointError: the run is of another network, or damaged.
    """
    if net is None and run is not None:
        net = load_frozen(model, run, which)
    where = Path(cache_dir) if cache_dir is not None else None
    if net is not None:
        return open_cache(Path(dataset), model, expected_components(net, preprocess, dtype, index), where), net
    recorded: list[FrozenNetwork] = []

    def expected(manifest: Mapping[str, Any]) -> dict[str, Any]:        # the network each candidate records
        info = manifest.get("info") or {}
        if not info.get("run"):
            raise InputNotFoundError(f"the cache's manifest records no checkpoint run (info.run); give the "
                                     f"{model} run on the command line")
        recorded.append(load_frozen(model, info["run"], str(info.get("which", "best"))))
        return expected_components(recorded[-1], preprocess, dtype, index)

    store = open_cache(Path(dataset), model, expected, where)
    return store, recorded[-1]                  # the search stops at the first match: the last one loaded
