"""Model stage: RANSAC plane and minimum-area rectangle per deposit."""

from explorer.model.plane import Plane, PlaneFitError, fit_plane, orient_normal, refit_svd
from explorer.model.polygon import (
    Polygon,
    fit_polygons,
    min_area_rectangle,
    model_boxes,
    plane_basis,
)

__all__ = [
    "Plane",
    "PlaneFitError",
    "Polygon",
    "fit_plane",
    "fit_polygons",
    "min_area_rectangle",
    "model_boxes",
    "orient_normal",
    "plane_basis",
    "refit_svd",
]
