"""datakit: verified, fast data pipeline for ensemble imitation-learning driving policies."""

from datakit import errors, schema

__all__ = ["errors", "schema", "__version__"]
__version__ = "0.1.0"
