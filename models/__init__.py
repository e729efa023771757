"""Networks of the ensemble (MPN, DPN, BRN, merging, APN, PID); imports nothing from datakit."""
