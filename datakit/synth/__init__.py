"""The synthetic town: a small driving simulator that writes rollouts in the native layout."""
