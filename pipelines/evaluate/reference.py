"""The paper's closed-loop numbers, shown beside ours in every results table (a scale, not a target).

Manjunatha & Tsiotras, "Beyond One Model Fits All": CARLA Town02, weather unseen in training, 20 vehicles and
20 pedestrians, random start/goal about 0.65 km apart, averages over 15 runs; RC in %, IN/km as in
:mod:`pipelines.evaluate.metrics` (§ Metrics). Their summary kept the 5 best episodes and counted only lane
invasions (``/work/shared/paper/NOTES.md``), so the numbers are not comparable one to one with ours.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

__all__ = ["PaperResult", "PAPER_RESULTS"]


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
