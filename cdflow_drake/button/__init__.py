"""The paper's whole-body button task (Table I): button placements and the kinematic projection that presses one.

- ``placements``: where the buttons are (``generate_placements``: seeded, every one touchable by construction;
  ``button_scene``: the ``Scene`` of one button);
- ``projection``: one trial (``run_trial``: project the Panda's ready pose ``HOME_Q`` onto the button with a field
  until Drake reports contact), its step rules (``search_step``), the self-distance correction
  (``self_safe_step``) and sample-and-verify (``touching_sample``);
- ``exact``: where the exact CDF's projection lands (``exact_projection``: Algorithm 1 from the start;
  ``exact_trial``: one placement, judged by Drake, beside the learned fields' first step; their table per
  placement category is ``cdflow_drake.metrics.exact_reference_stats``).

The command line, its result rows and Table I are ``benchmarks.button`` and ``benchmarks.button_exact``.
"""

from __future__ import annotations

from .exact import EXACT_KEYS, exact_projection, exact_trial
from .placements import (
    ARM_BODIES,
    BUTTON_RADIUS,
    CATEGORIES,
    EE_BODIES,
    HOME_Q,
    PROPORTIONS,
    SHOULDER,
    SINGULAR_REACH,
    Witness,
    button_scene,
    fibonacci_sphere,
    generate_placements,
    in_region,
)
from .projection import (
    SEARCH_SCALES,
    SELF_ACTIVATION,
    STEP_RULES,
    robot_alone,
    run_trial,
    search_step,
    self_safe_step,
    touching_sample,
)

__all__ = [
    "ARM_BODIES",
    "BUTTON_RADIUS",
    "CATEGORIES",
    "EE_BODIES",
    "EXACT_KEYS",
    "HOME_Q",
    "PROPORTIONS",
    "SEARCH_SCALES",
    "SELF_ACTIVATION",
    "SHOULDER",
    "SINGULAR_REACH",
    "STEP_RULES",
    "Witness",
    "button_scene",
    "exact_projection",
    "exact_trial",
    "fibonacci_sphere",
    "generate_placements",
    "in_region",
    "robot_alone",
    "run_trial",
    "search_step",
    "self_safe_step",
    "touching_sample",
]
