"""Infrastructure: errors, atomic writes, locks, progress, settings, checkpoints, the run lifecycle."""
