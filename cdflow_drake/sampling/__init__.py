"""CDFlow's adaptive refinement sampling, OptimizeToBoundary and the CDF library, on the torch mirror."""

from .core import (
    SamplingResult,
    adaptive_refinement_sampling,
    build_library,
    cdf_from_library,
    count_modes,
    optimize_to_boundary,
    wrap_q1,
)

__all__ = [
    "SamplingResult",
    "adaptive_refinement_sampling",
    "build_library",
    "cdf_from_library",
    "count_modes",
    "optimize_to_boundary",
    "wrap_q1",
]
