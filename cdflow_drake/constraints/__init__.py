"""A scene field as a constraint C(q) >= margin: Drake ``MathematicalProgram`` and CasADi ``Callback``.

``drake``: ``add_field_constraint``, ``add_path_field_constraint``, ``field_constraint``.
``casadi``: ``FieldCallback`` (batched, sparse Jacobian), ``linearize``.
``evaluator``: ``FieldEvaluator`` (shared cache/timing), ``TorchField`` (torch callable fast path).
The submodules import pydrake / casadi; import them directly (``from cdflow_drake.constraints.drake import ...``).
"""

from .evaluator import FieldDeadlineError, FieldEvaluator, TorchField, as_evaluator, default_torch_threads

__all__ = ["FieldDeadlineError", "FieldEvaluator", "TorchField", "as_evaluator", "default_torch_threads"]
