"""MKL's conditional numerical reproducibility, which bit-identical training needs.

On some CPUs (seen on an AMD EPYC) MKL rounds a float32 product by where its
operands lie in memory unless ``MKL_CBWR`` asks for reproducible results; then a
population's member could differ from its solo run in the last bits. MKL reads
the variable at its first call, so :func:`request_reproducible` sets it (keeping
a value the user set) and warns if MKL already ran without it.
"""

from __future__ import annotations

import ctypes
import os
import sys
import warnings
from pathlib import Path

SETTING = "AVX2,STRICT"
_STRICT = 0x10000  # MKL_CBWR_STRICT


def _mode() -> int | None:
    """MKL's reproducibility mode as torch's MKL reports it (None: cannot tell)."""
    torch = sys.modules.get("torch")
    if torch is None or not getattr(torch, "__file__", None):
        return None
    try:
        library = ctypes.CDLL(str(Path(torch.__file__).parent / "lib" / "libtorch_cpu.so"))
        get = library.mkl_serv_cbwr_get  # MKL's internal name of mkl_cbwr_get
    except (OSError, AttributeError):
        return None
    get.restype, get.argtypes = ctypes.c_int, [ctypes.c_int]
    return int(get(-1))  # MKL_CBWR_ALL


def request_reproducible() -> None:
    """Set ``MKL_CBWR`` unless set; warn if torch's MKL has already started without it."""
    if "MKL_CBWR" in os.environ:
        return
    os.environ["MKL_CBWR"] = SETTING
    mode = _mode()
    if mode is not None and not mode & _STRICT:
        warnings.warn(
            "MKL ran a product before iasa was imported, so MKL_CBWR=AVX2,STRICT cannot "
            "take effect: results may differ in the last bits between a population and a "
            "solo run; import iasa before computing with torch, or set MKL_CBWR=AVX2,STRICT",
            RuntimeWarning,
            stacklevel=3,
        )
