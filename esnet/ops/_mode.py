"""The export switch of ``esnet.ops``: inside ``export_mode`` each op takes its traceable pure-torch path."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

_EXPORTING = False


@contextlib.contextmanager
def export_mode() -> Iterator[None]:
    """Within this context the ops (and ``esnet.models``' channel concat) take their traceable pure-torch paths:
    plain slices, products, means and gathers that ``torch.onnx.export`` records, in place of the custom autograd
    functions and strided views of the fast paths. Slower; for export only. Not thread-local."""
    global _EXPORTING
    previous, _EXPORTING = _EXPORTING, True
    try:
        yield
    finally:
        _EXPORTING = previous


def exporting() -> bool:
    """True inside ``export_mode``."""
    return _EXPORTING
