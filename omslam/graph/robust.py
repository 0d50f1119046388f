"""Robust statistics that the refinement's terms share (``graph.refine``, ``graph.dense``)."""

from __future__ import annotations

import numpy as np

HUBER_K = 1.345  # Huber's usual width (95 % efficiency), in units of the noise


def mad_sigma(residuals: np.ndarray, floor: float) -> float:
    """A noise from ``residuals``: 1.4826 x their median absolute value, the normal distribution's
    sigma that outliers do not inflate; never under ``floor`` (also where there are none)."""
    return max(1.4826 * float(np.median(np.abs(residuals))), floor) if len(residuals) else floor
