"""Training stages: the shared options, the training loop, and one module per network (MPN, DPN)."""
