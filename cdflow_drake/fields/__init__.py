"""Scene fields by name: ``sdf``, ``sdf-ee``, ``cdf``, ``cdflow``, ``cdflow-mc``, ``none`` (the null field),
``sdf-points`` (the exact SDF on the learned fields' points), and the reference ``cdf-first-order`` (the CDF to first
order from Drake's exact geometry)."""

from .base import FieldResult, JointSpaceBallField, Scene, SceneField, check_points, check_q
from .registry import (
    FIELD_NAMES,
    LEARNED_WEIGHTS,
    REFERENCE_FIELDS,
    check_field_name,
    field_names,
    labelled_weights,
    make_field,
    register_weights,
    use_weights,
    weights_of,
)

__all__ = [
    "FIELD_NAMES",
    "LEARNED_WEIGHTS",
    "REFERENCE_FIELDS",
    "FieldResult",
    "JointSpaceBallField",
    "Scene",
    "SceneField",
    "check_field_name",
    "field_names",
    "labelled_weights",
    "check_points",
    "check_q",
    "make_field",
    "register_weights",
    "use_weights",
    "weights_of",
]
