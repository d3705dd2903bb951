"""Benchmark scripts and their shared harnesses (docs/benchmarks.md); importable as
``benchmarks.<module>`` once carpush is installed, so no script edits sys.path."""
