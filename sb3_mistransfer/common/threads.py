"""
Single-threaded BLAS/LAPACK for small dense factorizations.

The model estimators factorize matrices of a few hundred to a thousand rows every iteration. At that size a
multi-threaded LAPACK gains little on an idle machine, but on a loaded one (more busy processes than cores) its
spinning threads make an eigen-decomposition of a 250 x 250 matrix take seconds instead of milliseconds. With
``threadpoolctl`` installed (the ``extra`` and ``test`` extras) these sections run on one BLAS thread; without it
they use the library default.
"""

import contextlib
from collections.abc import Iterator
from typing import Any

try:
    from threadpoolctl import ThreadpoolController
except ImportError:  # optional dependency
    ThreadpoolController = None

_controller: Any = None


@contextlib.contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Run the enclosed block with one BLAS thread (no-op without ``threadpoolctl``)."""
    global _controller
    if ThreadpoolController is None:
        yield
        return
    if _controller is None:  # inspecting the loaded libraries costs ~1 ms: once per process
        _controller = ThreadpoolController()
    with _controller.limit(limits=1, user_api="blas"):
        yield
