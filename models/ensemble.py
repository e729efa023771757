"""The ensemble: frozen MPN/DPN latents + the trainable BRN, merged into α_t, then the APN's waypoints.

Any of the paper's combinations (``COMBOS``: BRN; MPN+BRN; DPN+BRN; MPN+DPN+BRN; built by name with
``EnsembleConfig.for_combo``), with any merge kind; with the BRN alone P = 1 and the merge is the identity for
every kind. The embeddings are stacked in the fixed order ℓ_t, ℓ_{t+1}, η_t, δ_t (those enabled), so index p
of ``embeddings`` always means the same vector for a given config (the ablation zeroes them one at a time).

Inputs: ``images`` (B, T, C, H, W), the last frame being frame t. The MPN reads all T frames with the ego state
(B, T, S); the DPN reads frame t; the BRN reads the last ``brn.frames`` frames stacked as channels
(just frame t by default). Instead of recomputing the frozen networks, a dict may carry
their precomputed outputs (``latent_t``, ``latent_next``, ``dpn_latent``, e.g. from the embedding cache)
beside ``images``; the result is the same as computing them. With ``freeze_brn`` (a BRN trained in an
earlier run, frozen here) η_t may be given too (``eta``), and a dict holding every enabled embedding needs
no images at all: merge and APN then train on cached vectors only.

Shape legend: B batch, T time, C channels, H, W, S ego-state size, P embeddings, D latent, K waypoints.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterator

import torch
from torch import nn

from models._config import check_positive_int, dataclass_from_dict, sub_config
from models.apn import APN, APNConfig
from models.brn import BRN, BRNConfig
from models.dpn import DPN, DPNConfig
from models.encoder import EncoderConfig
from models.merge import MERGE_KINDS, Merge, MergeConfig
from models.mpn import MPN, MPNConfig

__all__ = ["COMBOS", "EMBEDDINGS", "PRECOMPUTED", "EnsembleConfig", "Ensemble"]

#: Names of the embeddings in their stacking order: ℓ_t, ℓ_{t+1} (MPN), η_t (BRN), δ_t (DPN).
EMBEDDINGS: tuple[str, ...] = ("latent_t", "latent_next", "eta", "dpn_latent")
#: Keys a forward-input dict may carry instead of recomputing a frozen network, per network.
PRECOMPUTED: dict[str, tuple[str, ...]] = {"mpn": ("latent_t", "latent_next"), "dpn": ("dpn_latent",),
                                           "brn": ("eta",)}   # the BRN's only with freeze_brn
IMAGES = "images"  # the key of the image window in a forward-input dict
#: The paper's combinations, named by the networks whose embeddings are merged (the BRN always takes part).
COMBOS: tuple[str, ...] = ("brn", "mpn+brn", "dpn+brn", "mpn+dpn+brn")
_COMBO_FLAGS = {"brn": (False, False), "mpn+brn": (True, False), "dpn+brn": (False, True), "mpn+dpn+brn": (True, True)}
_SET_BY_COMBO = ("use_mpn", "use_dpn", "merge_kind")  # EnsembleConfig fields for_combo sets from its arguments


@dataclass
class EnsembleConfig:
    """Which networks take part, how their embeddings merge, and every sub-network's config."""

    use_mpn: bool = True  # add ℓ_t and ℓ_{t+1} from the frozen MPN
    use_dpn: bool = True  # add δ_t from the frozen DPN (the BRN's η_t is always used)
    image_channels: int = 1  # C, channels of one frame (1 grayscale as in the paper, 3 RGB)
    merge_kind: str = "conv"  # one of MERGE_KINDS
    merge_stack_hidden: tuple[int, int] | None = None  # stack merge: first two FC widths (None: MergeConfig's rule)
    merge_attention_dim: int | None = None  # attention merge: query/key width (None: D)
    freeze_brn: bool = False  # the BRN was trained in an earlier run: frozen like the MPN/DPN, eta may be given
    mpn: MPNConfig = field(default_factory=MPNConfig)
    dpn: DPNConfig = field(default_factory=DPNConfig)
    brn: BRNConfig = field(default_factory=BRNConfig)
    apn: APNConfig = field(default_factory=APNConfig)

    def __post_init__(self) -> None:
        for name, cls in (("mpn", MPNConfig), ("dpn", DPNConfig), ("brn", BRNConfig), ("apn", APNConfig)):
            setattr(self, name, sub_config("EnsembleConfig", name, getattr(self, name), cls))
        if self.merge_kind not in MERGE_KINDS:
            raise ValueError(
                f"EnsembleConfig.merge_kind: expected one of {', '.join(MERGE_KINDS)}, got {self.merge_kind!r}"
            )
        d = self.apn.in_dim
        dims = {"brn.embed_dim": self.brn.embed_dim}
        if self.use_mpn:
            dims["mpn.encoder.latent_dim"] = self.mpn.encoder.latent_dim
        if self.use_dpn:
            dims["dpn.encoder.latent_dim"] = self.dpn.encoder.latent_dim
        for name, value in dims.items():
            if value != d:
                raise ValueError(f"EnsembleConfig.{name}: every embedding must have the APN's width apn.in_dim = {d} "
                                 f"to be merged, got {value}")
        check_positive_int("EnsembleConfig", "image_channels", self.image_channels)
        c = self.image_channels
        for name in ("mpn", "dpn"):
            if getattr(self, f"use_{name}") and getattr(self, name).encoder.in_channels != c:
                raise ValueError(f"EnsembleConfig.{name}.encoder.in_channels: the encoder reads frames of "
                                 f"image_channels = {c} channel(s), got {getattr(self, name).encoder.in_channels}")
        if self.use_mpn and self.use_dpn and self.mpn.encoder.image_hw != self.dpn.encoder.image_hw:
            raise ValueError(
                f"EnsembleConfig.dpn.encoder: the MPN and DPN read the same images, so their sizes must agree; "
                f"mpn has {self.mpn.encoder.image_hw}, dpn has {self.dpn.encoder.image_hw} (H, W) px"
            )
        if self.merge_stack_hidden is not None:
            self.merge_stack_hidden = tuple(self.merge_stack_hidden)  # type: ignore[assignment]  # JSON lists
        if self.brn.frame_channels != c:
            raise ValueError(f"EnsembleConfig.brn.frame_channels: the BRN stacks frames of image_channels = {c} "
                             f"channel(s), got {self.brn.frame_channels}")
        try:
            self.merge_config()
        except ValueError as e:
            raise ValueError(f"EnsembleConfig.merge_*: {e}") from e

    @classmethod
    def for_combo(
        cls,
        combo: str,
        merge: str = "conv",
        image_size: int = 256,
        image_channels: int = 1,
        brn_frames: int | None = None,
        **overrides: Any,
    ) -> "EnsembleConfig":
        """The config of one of the paper's combinations, the sub-networks at their defaults for the image size.

        Args:
            combo: one of ``COMBOS`` ("brn", "mpn+brn", "dpn+brn", "mpn+dpn+brn").
            merge: one of ``MERGE_KINDS``. With "brn" (P = 1) every kind is the identity, so the choice is
                recorded but changes nothing.
            image_size: px, side of the square frames the MPN and DPN read.
            image_channels: C, channels of one frame (1 grayscale, 3 RGB).
            brn_frames: frames the BRN stacks (None: 1, or the ``brn`` override's).
            **overrides: any other ``EnsembleConfig`` field (``mpn``, ``dpn``, ``brn``, ``apn``,
                ``merge_stack_hidden``, ``merge_attention_dim``); a sub-config given here replaces the one
                built from ``image_size`` / ``image_channels`` and must agree with them.

        Returns:
            The validated config; ``config.combo == combo``.

        Raises:
            ValueError: an unknown combo or merge (named, with the choices), an override of a field the
                combo sets or of no field at all, ``brn_frames`` together with a ``brn`` override, or an
                invalid resulting config.
        """
        where = "EnsembleConfig.for_combo"
        if combo not in _COMBO_FLAGS:
            raise ValueError(f"{where}: unknown combo {combo!r}; expected one of {', '.join(COMBOS)}")
        if merge not in MERGE_KINDS:
            raise ValueError(f"{where}: unknown merge {merge!r}; expected one of {', '.join(MERGE_KINDS)}")
        fixed = sorted(set(overrides) & set(_SET_BY_COMBO))
        if fixed:
            raise ValueError(f"{where}: {fixed} follow from combo and merge; choose those instead")
        unknown = sorted(set(overrides) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(f"{where}: unknown option(s) {unknown}; known: {sorted(cls.__dataclass_fields__)}")
        if brn_frames is not None and "brn" in overrides:
            raise ValueError(f"{where}: give brn_frames or a brn config (with its frames), not both")
        enc = EncoderConfig(image_size=image_size, in_channels=image_channels)
        use_mpn, use_dpn = _COMBO_FLAGS[combo]
        defaults = {
            "mpn": MPNConfig(encoder=enc),
            "dpn": DPNConfig(encoder=enc),
            "brn": BRNConfig(frames=1 if brn_frames is None else brn_frames, frame_channels=image_channels),
        }
        return cls(use_mpn=use_mpn, use_dpn=use_dpn, image_channels=image_channels, merge_kind=merge,
                   **{**defaults, **overrides})

    @property
    def combo(self) -> str:
        """The combination's name in ``COMBOS``, e.g. "mpn+dpn+brn"."""
        return next(name for name, flags in _COMBO_FLAGS.items() if flags == (self.use_mpn, self.use_dpn))

    @property
    def brn_frames(self) -> int:
        """How many of the last frames the BRN stacks as channels (``brn.frames``)."""
        return self.brn.frames

    @property
    def embeddings(self) -> tuple[str, ...]:
        """The enabled embeddings' names, in stacking order (a subsequence of ``EMBEDDINGS``)."""
        used = {"latent_t": self.use_mpn, "latent_next": self.use_mpn, "eta": True, "dpn_latent": self.use_dpn}
        return tuple(name for name in EMBEDDINGS if used[name])

    def merge_config(self) -> MergeConfig:
        """The merge's config: this kind over P = len(embeddings) embeddings of width D."""
        return MergeConfig(kind=self.merge_kind, num_embeddings=len(self.embeddings), dim=self.apn.in_dim,
                           stack_hidden=self.merge_stack_hidden, attention_dim=self.merge_attention_dim)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict for config.json."""
        d = {name: getattr(self, name) for name in self.__dataclass_fields__}
        for name in ("mpn", "dpn", "brn", "apn"):
            d[name] = d[name].to_dict()
        if d["merge_stack_hidden"] is not None:
            d["merge_stack_hidden"] = list(d["merge_stack_hidden"])
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "EnsembleConfig":
        """Inverse of `to_dict`; unknown keys raise ValueError naming them."""
        return dataclass_from_dict(cls, d)


class Ensemble(nn.Module):
    """Frozen MPN/DPN + trainable BRN → embeddings (B, P, D) → merge → α_t (B, D) → APN → waypoints (B, K, 2)

    The MPN and DPN (and the BRN with ``freeze_brn``) have ``requires_grad`` False and stay in eval mode
    (batch-norm statistics frozen) even after ``.train()``; load their trained weights with
    ``ensemble.mpn.load_state_dict(...)``.
    """

    def __init__(self, cfg: EnsembleConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.mpn = _freeze(MPN(cfg.mpn)) if cfg.use_mpn else None
        self.dpn = _freeze(DPN(cfg.dpn)) if cfg.use_dpn else None
        self.brn = _freeze(BRN(cfg.brn)) if cfg.freeze_brn else BRN(cfg.brn)
        self.merge = Merge(cfg.merge_config())
        self.apn = APN(cfg.apn)

    @property
    def embedding_names(self) -> tuple[str, ...]:
        """Names of the P stacked embeddings, in order (index p of ``embeddings``)."""
        return self.cfg.embeddings

    @property
    def frozen(self) -> tuple[str, ...]:
        """Names of the frozen sub-networks ("mpn", "dpn", and "brn" with ``freeze_brn``)."""
        return tuple(n for n, on in (("mpn", self.mpn is not None), ("dpn", self.dpn is not None),
                                     ("brn", self.cfg.freeze_brn)) if on)

    @property
    def precomputable(self) -> tuple[str, ...]:
        """The embeddings a forward-input dict may carry instead of computing them (the frozen networks')."""
        return tuple(name for net in self.frozen for name in PRECOMPUTED[net])

    def train(self, mode: bool = True) -> "Ensemble":
        """Set the trainable parts' mode; the frozen networks always stay in eval mode.

        Called before every training step: a frozen network (most of the modules) is set to eval again
        only when its own flag says something switched it to training, instead of walking its
        submodules every step (``nn.Module.train`` on the whole tree costs milliseconds per step).
        """
        self.training = mode
        frozen = self.frozen
        for name, child in self.named_children():
            if name not in frozen:
                child.train(mode)
            elif child.training:
                child.eval()
        return self

    def trainable_parameters(self) -> Iterator[nn.Parameter]:
        """The parameters an optimiser should get: BRN (unless frozen), merge and APN."""
        return (p for p in self.parameters() if p.requires_grad)

    def forward(
        self,
        images: torch.Tensor | dict[str, torch.Tensor],
        ego: torch.Tensor | None,
        command: torch.Tensor,
        speed: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Predict waypoints.

        Args:
            images: (B, T, C, H, W) frames in [0, 1] with frame t last; or a dict with ``images`` and any of the
                precomputed frozen outputs ``latent_t`` and ``latent_next`` (both or neither, (B, D)),
                ``dpn_latent`` (B, D) and, with ``freeze_brn``, ``eta`` (B, D); missing ones are computed from
                the images, which may be left out when every enabled embedding is given.
            ego: (B, T, S) filtered ego state, needed only when the MPN latents are computed here.
            command: (B,) integer branch index (0 follow, 1 straight, 2 left, 3 right).
            speed: (B,) the measured speed, m/s (the APN speed head's input with ``apn.speed_input``).

        Returns:
            ``waypoints`` (B, K, 2), ``deltas`` (B, K, 2), ``speed`` (B,) with the APN speed head, ``alpha``
            (B, D), ``embeddings`` (B, P, D), and each embedding by its name in ``embedding_names``.

        Raises:
            ValueError: a missing or misshapen input, or a precomputed latent of a network this config
                does not use.
        """
        vectors = self.embed(images, ego)
        embeddings = torch.stack([vectors[name] for name in self.embedding_names], dim=1)  # P × (B, D) -> (B, P, D)
        return {**vectors, "embeddings": embeddings, **self.decide(embeddings, command, speed)}

    def embed(
        self, images: torch.Tensor | dict[str, torch.Tensor], ego: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """Every enabled embedding by name, each (B, D); the frozen ones without gradients. Args as `forward`."""
        given = dict(images) if isinstance(images, dict) else {IMAGES: images}
        frames = self._check_given(given)
        b = frames.shape[0] if frames is not None else next(len(v) for k, v in given.items() if k != IMAGES)
        d = self.cfg.apn.in_dim
        out: dict[str, torch.Tensor] = {}
        if self.mpn is not None:
            if "latent_t" in given:
                out["latent_t"], out["latent_next"] = given["latent_t"], given["latent_next"]
            else:
                if ego is None:
                    raise ValueError("Ensemble: the MPN latents are not precomputed, so ego (B, T, S) is required")
                out.update(self.mpn.embed(frames, ego))  # latent_t, latent_next: (B, D)
        if self.dpn is not None:
            out["dpn_latent"] = given["dpn_latent"] if "dpn_latent" in given else self.dpn.embed(frames[:, -1])
        n = self.cfg.brn_frames
        if "eta" in given:
            out["eta"] = given["eta"]
        elif self.cfg.freeze_brn:
            with torch.no_grad():
                out["eta"] = self.brn(frames[:, -n:].flatten(1, 2))  # (B, n, C, H, W) -> (B, n·C, H, W) -> (B, D)
        else:
            out["eta"] = self.brn(frames[:, -n:].flatten(1, 2))  # (B, n, C, H, W) -> (B, n·C, H, W) -> (B, D)
        dtype = frames.dtype if frames is not None else torch.get_default_dtype()
        for name, vector in out.items():
            if tuple(vector.shape) != (b, d):
                raise ValueError(f"Ensemble: {name} must have shape ({b}, {d}), got {tuple(vector.shape)}")
            out[name] = vector.to(dtype)  # cached latents are stored as fp16
        return out

    def decide(self, embeddings: torch.Tensor, command: torch.Tensor,
               speed: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Merge stacked embeddings (B, P, D) and predict: ``alpha`` (B, D) plus the APN's outputs (``speed``: the
        measured speed, (B,) m/s, for a speed head that reads it).

        The ablation calls this directly with one embedding zeroed.
        """
        alpha = self.merge(embeddings)  # (B, P, D) -> (B, D)
        if speed is None and self.apn.cfg.speed_input:      # waypoints only (the ablation): the head reads 0
            speed = alpha.new_zeros(alpha.shape[0])
        return {"alpha": alpha, **self.apn(alpha, command, speed)}

    def _check_given(self, given: dict[str, torch.Tensor]) -> torch.Tensor | None:
        """Validate a forward-input dict; returns the images (B, T, C, H, W), or None when every embedding is given."""
        allowed = {IMAGES, *self.precomputable}
        unexpected = sorted(set(given) - allowed)
        if unexpected:
            why = ("; eta is computed by the BRN being trained (precompute it only with freeze_brn)"
                   if "eta" in unexpected and not self.cfg.freeze_brn else "")
            raise ValueError(f"Ensemble: unexpected input(s) {unexpected} for embeddings {list(self.embedding_names)}; "
                             f"allowed: {sorted(allowed)}{why}")
        if ("latent_t" in given) != ("latent_next" in given):
            raise ValueError("Ensemble: give both precomputed MPN latents 'latent_t' and 'latent_next', or neither")
        lacking = [name for name in self.embedding_names if name not in given]
        if IMAGES not in given:
            if lacking:
                raise ValueError(f"Ensemble: the input dict needs 'images' (B, T, C, H, W) to compute {lacking} "
                                 f"(only the frozen networks' embeddings, {list(self.precomputable)}, may be given)")
            return None
        frames = given[IMAGES]
        c, n = self.cfg.image_channels, self.cfg.brn_frames
        if frames.dim() != 5 or frames.shape[2] != c or frames.shape[1] < n:
            raise ValueError(f"Ensemble: images must have shape (B, T ≥ {n}, {c}, H, W), got {tuple(frames.shape)}")
        return frames


def _freeze(module: nn.Module) -> nn.Module:
    module.requires_grad_(False)
    return module.eval()
