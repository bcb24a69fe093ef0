"""numba's ``njit`` where numba is installed (it is a dependency), else a decorator that leaves the function as
it is: the compiled fast paths (:mod:`app.vision.fastpath`, :mod:`app.wiimote.fastpath`) then run as plain
Python, and their callers use the numpy reference code instead (``AVAILABLE`` is False)."""

from __future__ import annotations

from typing import Any

__all__ = ["AVAILABLE", "njit"]

try:  # pragma: no cover - exercised when numba is installed (it is a dependency)
    from numba import njit

    AVAILABLE = True
except ImportError:  # pragma: no cover
    AVAILABLE = False

    def njit(*args: Any, **kwargs: Any) -> Any:  # type: ignore[no-redef]
        def wrap(f: Any) -> Any:
            return f

        return wrap
