"""What every stage of ``pipelines`` shares: the batch → network contract, run directories, checkpoints, devices."""
