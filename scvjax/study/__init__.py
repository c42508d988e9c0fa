"""Study settings and batches: scenarios, uncertainty samplers, robustness sweeps, device sharding and multi-process runs."""
