"""Bridges to external benchmarks. Each submodule guards its benchmark's imports, so importing
one never requires the benchmark (or Lightning) to be installed."""
