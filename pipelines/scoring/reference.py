"""The paper's numbers, shown beside ours (a scale, not a target): the closed-loop results and Table V's ablation.

Manjunatha & Tsiotras, "Beyond One Model Fits All": CARLA Town02, weather unseen in training, 20 vehicles and
20 pedestrians, random start/goal about 0.65 km apart; the paper reports averages over fifteen runs, and
its IN/km counts collisions with vehicles and pedestrians, lane deviations and off-road excursions — the
definition our tables follow (:mod:`pipelines.scoring.metrics`). The authors' public code differs from the
paper: its summary keeps the 5 best episodes and counts lane invasions only. Either way the numbers come
from CARLA, ours from the synthetic town: a scale, not comparable one to one.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

__all__ = ["PaperResult", "PAPER_RESULTS", "EMBEDDING_SYMBOLS", "PAPER_ORDER", "PATH_TYPES", "PAPER_TABLE_V",
           "HORIZONS"]


@dataclass(frozen=True)
class PaperResult:
    """One reported closed-loop result."""

    combo: str              # embeddings merged, e.g. "mpn+dpn+brn"
    merge: str              # "conv" (unconstrained), "convex" (constrained), "none" (BRN alone)
    rc_pct: float           # %, route completion
    in_per_km: float        # infractions per km
    where: str              # table or section of the paper

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


PAPER_RESULTS: tuple[PaperResult, ...] = (
    PaperResult("brn", "none", 74.56, 41.32, "§ General Performance Analysis (baseline)"),
    PaperResult("mpn+brn", "conv", 88.34, 34.53, "Table III"),
    PaperResult("dpn+brn", "conv", 96.17, 25.17, "Table III"),
    PaperResult("mpn+dpn+brn", "conv", 98.85, 26.49, "Table III"),
    PaperResult("mpn+brn", "convex", 85.98, 40.89, "Table IV"),
    PaperResult("dpn+brn", "convex", 92.79, 29.81, "Table IV"),
    PaperResult("mpn+dpn+brn", "convex", 97.75, 35.65, "Table IV"),
)


# ---- Table V: the ablation -------------------------------------------------------------------------

#: How the paper writes each embedding.
EMBEDDING_SYMBOLS: dict[str, str] = {"dpn_latent": "δ_t", "eta": "η_t", "latent_t": "ℓ_t", "latent_next": "ℓ_{t+1}"}
#: The paper's column order of Table V.
PAPER_ORDER: tuple[str, ...] = ("dpn_latent", "eta", "latent_t", "latent_next")
#: Path type → APN branches (``datakit.schema.BRANCHES``: 0 follow, 1 straight, 2 left, 3 right).
PATH_TYPES: dict[str, tuple[int, ...]] = {"left": (2,), "right": (3,), "straight": (1,), "follow": (0,)}
#: Table V of the paper (MPN+DPN+BRN, conv merge; the paper names no town, the authors' code used Town01 data):
#: path → horizon → embedding → value.
PAPER_TABLE_V: dict[str, dict[str, dict[str, float]]] = {
    "left": {"short": {"dpn_latent": 0.1164, "eta": 0.370, "latent_t": 0.0034, "latent_next": 0.237},
             "long": {"dpn_latent": 0.0896, "eta": 0.382, "latent_t": 0.0037, "latent_next": 0.306}},
    "right": {"short": {"dpn_latent": 0.129, "eta": 0.310, "latent_t": 0.0039, "latent_next": 0.237},
              "long": {"dpn_latent": 0.093, "eta": 0.330, "latent_t": 0.0035, "latent_next": 0.364}},
    "straight": {"short": {"dpn_latent": 0.124, "eta": 0.384, "latent_t": 0.0049, "latent_next": 0.234},
                 "long": {"dpn_latent": 0.118, "eta": 0.358, "latent_t": 0.0046, "latent_next": 0.407}},
}
HORIZONS: tuple[str, ...] = ("short", "long")    # waypoint 0 (w_near, 5 m) and 1 (w_far, 10 m)
