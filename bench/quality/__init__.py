"""The simulator's quality checks over many episodes and across devices (`python -m bench.quality.<name>`)."""
