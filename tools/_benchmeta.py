"""The tools/ scripts' name for :mod:`sim.bench_metadata` (they import it as ``_benchmeta``)."""

from sim.bench_metadata import bench_metadata  # noqa: F401

__all__ = ["bench_metadata"]
