"""Benchmarks of dronestab's hot paths (`python -m dronestab.bench.link`). Not run by the services."""
