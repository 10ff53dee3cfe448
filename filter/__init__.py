"""The SAFER-Splat control-barrier-function safety filter (paper Sections IV-V).

Pure numerical code: numpy, scipy and piqp only; no I/O.
"""

from . import distance
from .ellipsoids import EllipsoidSet, SanitiseReport
from .safety_filter import STATUS_OVER_BUDGET, VARIANTS, FilterConfig, FilterResult, SafetyFilter, error_margin_m

__all__ = ["EllipsoidSet", "FilterConfig", "FilterResult", "STATUS_OVER_BUDGET", "SafetyFilter", "SanitiseReport",
           "VARIANTS", "distance", "error_margin_m"]
