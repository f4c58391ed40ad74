"""Closed-loop evaluation: policies (``policies.py``), the keypose loop (``closed_loop.py``),
latency (``latency.py``), the harness over tasks, seeds, workers and shards (``harness.py``) and
the result tables (``report.py``)."""
