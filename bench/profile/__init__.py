"""Profilers: where the simulator's time goes, kernel by kernel and stage by stage (`python -m bench.profile.<name>`)."""
