"""Whether ``torch.compile`` is tracing: code that picks a form inductor fuses better asks this.

``torch.compiler.is_compiling`` came with torch 2.3; on 2.1 and 2.2 the same answer comes from
``torch._dynamo``. Under tracing the answer is a constant, so the branch costs nothing.
"""

from __future__ import annotations

import torch

if hasattr(torch.compiler, "is_compiling"):
    is_compiling = torch.compiler.is_compiling
else:  # torch 2.1 and 2.2

    def is_compiling() -> bool:
        """Whether ``torch.compile`` is tracing the caller."""
        import torch._dynamo

        return bool(torch._dynamo.is_compiling())
