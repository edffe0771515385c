"""Experiments, the two-stage run graph, scheduling, reports and the ``classroom`` CLI."""

__all__: list[str] = []
