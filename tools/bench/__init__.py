"""Benchmarks: commands that print figures (`python -m tools.bench NAME --json`)."""
