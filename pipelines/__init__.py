"""Stages that train, cache, evaluate and analyse, built from datakit and models."""
