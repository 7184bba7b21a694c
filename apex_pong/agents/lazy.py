"""Names a package imports on first use (PEP 562), so that importing it stays cheap.

``apex_pong`` and ``apex_pong.agents`` both keep torch-backed names this way: a process that
needs only numpy (a replay shard, a state-observation actor) imports them without torch.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any


def lazy_names(
    package: str, table: Mapping[str, str], namespace: dict[str, Any]
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package``: a name of ``table`` is imported from the module
    it maps to when first asked for, then kept in ``namespace`` (the package's globals), so
    later lookups skip ``__getattr__``."""

    def __getattr__(name: str) -> Any:
        if name in table:
            value = getattr(importlib.import_module(table[name]), name)
            namespace[name] = value
            return value
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted({*namespace, *table})

    return __getattr__, __dir__
