"""Networks of the ensemble (MPN, DPN, BRN, merging, APN, PID); imports nothing from datakit."""

from models.apn import APN, APNConfig, speed_l1, waypoint_l1
from models.brn import BRN, BRNConfig
from models.dpn import DPN, IGNORE_INDEX, DPNConfig
from models.encoder import Decoder, Encoder, EncoderConfig
from models.ensemble import COMBOS, EMBEDDINGS, PRECOMPUTED, Ensemble, EnsembleConfig
from models.merge import MERGE_KINDS, Merge, MergeConfig
from models.mpn import MPN, MPNConfig
from models.pid import PIDConfig, PIDController
from models.registry import NETWORKS, SUMMARY_KEYS, SUMMARY_KINDS, build, config_class, summary

__all__ = [
    # autoencoder (part of the MPN and the DPN)
    "EncoderConfig",
    "Encoder",
    "Decoder",
    # the three modelling approaches
    "MPNConfig",
    "MPN",
    "DPNConfig",
    "DPN",
    "IGNORE_INDEX",
    "BRNConfig",
    "BRN",
    # merging, action prediction, control
    "MERGE_KINDS",
    "MergeConfig",
    "Merge",
    "APNConfig",
    "APN",
    "waypoint_l1",
    "speed_l1",
    "PIDConfig",
    "PIDController",
    # the assembled policy
    "COMBOS",
    "EMBEDDINGS",
    "PRECOMPUTED",
    "EnsembleConfig",
    "Ensemble",
    # registry
    "NETWORKS",
    "SUMMARY_KEYS",
    "SUMMARY_KINDS",
    "build",
    "config_class",
    "summary",
]
