"""CDFlow configuration-space distance fields for the Franka Panda, built on Drake.

The public API, ``import cdflow_drake as cd``:

- scenes and fields: ``cd.Scene`` (``from_problem``, ``from_meshes``, ``from_plant``, ``from_points``,
  ``from_obstacles``), ``cd.make_field(name, scene)`` (``cd.FIELD_NAMES``), ``cd.SceneField``, ``cd.FieldResult``;
- planning: ``cd.plan(problem_or_start_goal, field, solver, planner, **options)`` -> ``cd.PlanResult``, with the
  presets ``cd.REACTIVE_PRESETS`` and ``cd.TRAJOPT_PRESETS``;
- constraints: ``cd.add_field_constraint(prog, field, q_vars, margin)`` (Drake ``MathematicalProgram``);
- ground truth: ``cd.DrakeOracle`` (``for_problem``, ``for_scene``); joint limits ``cd.MBM`` and ``cd.DATASHEET``;
- data: ``cd.load_problem(set_name, index)`` (``motionbenchmaker_data``).

Each name is imported on first use (PEP 562), so ``import cdflow_drake`` loads no torch, Drake or CasADi; the
submodule paths (``cdflow_drake.fields``, ``.planners``, ``.oracle``, ...) hold the same objects.
"""

from . import lazy as _lazy

_EXPORTS: dict[str, str] = {
    "Scene": "cdflow_drake.fields.base",
    "SceneField": "cdflow_drake.fields.base",
    "FieldResult": "cdflow_drake.fields.base",
    "FIELD_NAMES": "cdflow_drake.fields.registry",
    "make_field": "cdflow_drake.fields.registry",
    "plan": "cdflow_drake.planners.api",
    "PlanResult": "cdflow_drake.planners.result",
    "REACTIVE_PRESETS": "cdflow_drake.planners.reactive",
    "TRAJOPT_PRESETS": "cdflow_drake.planners.trajopt",
    "add_field_constraint": "cdflow_drake.constraints.drake",
    "DrakeOracle": "cdflow_drake.oracle",
    "DATASHEET": "cdflow_drake.limits",
    "MBM": "cdflow_drake.limits",
    "load_problem": "motionbenchmaker_data",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = _lazy.lazy_exports(__name__, _EXPORTS, hidden=("lazy", "_lazy"))
