"""Open-loop evaluation of a policy over a split (``datakit evaluate``); the embedding ablation (``datakit ablate``)."""

from pipelines.evaluate.ablation import (
    ABLATION_FORMAT,
    AblateConfig,
    AblateSummary,
    AblationTable,
    ablate_embeddings,
    run as ablate,
)
from pipelines.evaluate.batches import PolicyBatch, policy_batches
from pipelines.evaluate.openloop import EVAL_FORMAT, EvaluateConfig, EvaluateSummary, evaluate

__all__ = ["ABLATION_FORMAT", "AblateConfig", "AblateSummary", "AblationTable", "ablate_embeddings", "ablate",
           "PolicyBatch", "policy_batches", "EVAL_FORMAT", "EvaluateConfig", "EvaluateSummary", "evaluate"]
