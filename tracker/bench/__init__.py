"""Benchmarks: `any6d bench <what>` runs tracker/bench/<what>.py run(args) (flags in tracker/cli/bench.py)."""
