"""Model stage: RANSAC plane and minimum-area rectangle per deposit."""

from explorer.model.fragments import MergedBox, collinear_groups, merge_group
from explorer.model.incremental import IncrementalModel, surface_digest
from explorer.model.plane import Plane, PlaneFitError, fit_plane, orient_normal, refit_svd
from explorer.model.polygon import (
    Polygon,
    fit_box,
    fit_polygons,
    min_area_rectangle,
    model_boxes,
    plane_basis,
)
from explorer.model.surface import elongation, flatness, surface_normal

__all__ = [
    "IncrementalModel",
    "MergedBox",
    "Plane",
    "PlaneFitError",
    "Polygon",
    "collinear_groups",
    "elongation",
    "fit_box",
    "fit_plane",
    "fit_polygons",
    "flatness",
    "merge_group",
    "min_area_rectangle",
    "model_boxes",
    "orient_normal",
    "plane_basis",
    "refit_svd",
    "surface_digest",
    "surface_normal",
]
