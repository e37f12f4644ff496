"""Benchmarks: each module has ``run() -> dict`` and writes ``bench/results/<name>.json``.

``python -m bench`` runs them all; ``python -m bench sim`` runs one.
"""
