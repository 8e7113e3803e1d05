"""numpy's C functions without their Python wrappers, for the vectorised fleet's per-tick
calls: `np.einsum` (optimize=False) and `np.count_nonzero` wrap these C functions at ~1 µs and
~0.3 µs a call, and `np.clip` wraps the clip ufunc. The same results; numpy's public functions
where its layout differs.

Public API: einsum, count_nonzero, clip
"""

from __future__ import annotations

import numpy as np

try:
    from numpy._core.multiarray import c_einsum as einsum
    from numpy._core.multiarray import count_nonzero
    from numpy._core.umath import clip  # type: ignore[attr-defined]
except ImportError:  # pragma: no cover - another numpy layout
    einsum, count_nonzero, clip = np.einsum, np.count_nonzero, np.clip

__all__ = ["clip", "count_nonzero", "einsum"]
