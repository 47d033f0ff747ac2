"""Whether ``torch.compile`` is tracing (code that picks a form inductor fuses better asks this),
and small constant tensors that stay constants there.

Under tracing :func:`is_compiling` is a constant, so the branch costs nothing. ``torch._dynamo``
is imported only where a size is marked dynamic (it takes about 1.5 s to import, which
``import physlit_aug`` and the CLI's ``--help`` should not pay).
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

is_compiling = torch.compiler.is_compiling
"""Whether ``torch.compile`` is tracing the caller."""


def constant(values: tuple[float, ...], dtype: torch.dtype, device: torch.device) -> Tensor:
    """``values`` as a 1-d tensor, built once per dtype and device and kept (a normal tensor even
    when first asked for under ``torch.inference_mode``, so autograd can use it later); while
    compiling, built in the graph instead (dynamo does not trace through ``lru_cache``), where it
    is a constant."""
    if is_compiling():
        return torch.tensor(values, dtype=dtype, device=device)
    return _kept(values, dtype, device)


@functools.lru_cache(maxsize=32)
def _kept(values: tuple[float, ...], dtype: torch.dtype, device: torch.device) -> Tensor:
    with torch.inference_mode(False), torch.no_grad():
        return torch.tensor(values, dtype=dtype, device=device)


def mark_dynamic_dims(tensor: Tensor | None, dims: Sequence[int]) -> None:
    """Tell ``torch.compile`` that ``dims`` of ``tensor`` vary between calls (one graph for
    all their sizes instead of a recompile per size); sizes 0 and 1 keep their own graph."""
    if tensor is None:
        return
    import torch._dynamo

    for dim in dims:
        torch._dynamo.maybe_mark_dynamic(tensor, dim)


def size_oblivious() -> contextlib.AbstractContextManager[object]:
    """A context in which ``torch.compile`` reasons about dynamic sizes without specialising
    on 0 and 1, so that a graph first compiled for a batch of one image also serves batches of
    sixteen (and the other way round): the graph count then does not depend on which batch
    size came first. Where torch lacks the option, a context that does nothing."""
    from torch.fx.experimental import _config as fx_config

    if hasattr(fx_config, "backed_size_oblivious"):
        patch: Any = getattr(fx_config, "patch")  # noqa: B009  (installed by torch at import)
        return patch(backed_size_oblivious=True)
    return contextlib.nullcontext()

