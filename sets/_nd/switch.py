"""The switch between the n-D kernels' vectorised paths (the default) and the reference loops they replace: one
object that every kernel module reads when called, so that ``reference_path()`` flips them all (the tests and the
benchmark that compare both paths)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator


class KernelPath:
    """Which n-D kernels run: the vectorised ones (``fast``, the default; same results) or the reference loops."""

    def __init__(self) -> None:
        self.fast = True

    @contextlib.contextmanager
    def reference(self) -> Iterator[None]:
        """Run the block with the reference (loop and one-LP-per-row) n-D algorithms instead of the fast ones."""
        old, self.fast = self.fast, False
        try:
            yield
        finally:
            self.fast = old


KERNELS = KernelPath()
