"""Names a package exports on first use (PEP 562), so importing the package stays light."""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable


def lazy_exports(
    module_name: str, exports: dict[str, str], package: str | None = None, hidden: tuple[str, ...] = ()
) -> tuple[Callable[[str], object], Callable[[], list[str]]]:
    """The ``__getattr__`` and ``__dir__`` of module ``module_name``: name -> the module ``exports[name]`` that
    holds it (relative to ``package`` when given), imported when the name is first asked for and then kept in the
    module's namespace. ``__dir__`` lists the exports and the module's other names but ``hidden`` ones."""

    def __getattr__(name: str) -> object:
        target = exports.get(name)
        if target is None:
            raise AttributeError(f"module {module_name!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f".{target}" if package else target, package), name)
        setattr(sys.modules[module_name], name, value)
        return value

    def __dir__() -> list[str]:
        return sorted((set(vars(sys.modules[module_name])) | set(exports)) - set(hidden))

    return __getattr__, __dir__
