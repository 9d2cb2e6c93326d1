"""swaap: red-teaming learned world models (SWAAP: stealthy world-model manipulation via data
poisoning)."""

__version__ = "0.1.0"
