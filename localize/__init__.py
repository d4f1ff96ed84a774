"""Localization with neural maps: solvers, the evaluation loop, metrics, sequences, stitched maps, the SfM baseline."""
