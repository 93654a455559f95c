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

try:
    from threadpoolctl import threadpool_limits
except ImportError:  # optional dependency
    threadpool_limits = None


@contextlib.contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Run the enclosed block with one BLAS thread (no-op without ``threadpoolctl``)."""
    if threadpool_limits is None:
        yield
        return
    with threadpool_limits(limits=1, user_api="blas"):
        yield
