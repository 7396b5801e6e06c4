"""Build and load the compiled CPU Lemke kernel of :func:`flightstack.solvers.lcp.lemke`.

The same algorithm as the batched torch path, one problem at a time in C (the tableau of one problem,
n x (2n+1), stays in L1 cache; the batched torch path is bound by per-op dispatch and by streaming the whole
batch's tableau through memory on every pivot). The C source is the template ``lemke_kernel.c.in`` (package data)
instantiated per REAL type, built once with the system C compiler (``$CC``, else ``gcc``/``cc``), cached by source
hash in a private directory (``FLIGHTSTACK_CACHE_DIR`` first) and loaded by ctypes; ``FLIGHTSTACK_LEMKE_KERNEL=0``
switches it off (lcp.py then uses the torch path).
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
from importlib import resources
from pathlib import Path

log = logging.getLogger("flightstack.solvers.lcp")

__all__ = ["KernelOffError", "build_kernel", "check_private"]

# the C source: a template instantiated per REAL type (package data next to this module)
_KERNEL_TEMPLATE_FILE = "lemke_kernel.c.in"

_KERNEL_HEADER = "#include <float.h>\n#include <math.h>\n#include <stdint.h>\n#include <stdlib.h>\n"
_KERNEL_CFLAGS = ("-O3", "-shared", "-fPIC", "-std=c99", "-fno-fast-math", "-ffp-contract=off")
_KERNEL_ENV = "FLIGHTSTACK_LEMKE_KERNEL"  # "0" / "off": never build or use the compiled kernel


def _kernel_source() -> str:
    template = resources.files("flightstack.solvers").joinpath(_KERNEL_TEMPLATE_FILE).read_text()
    out = [_KERNEL_HEADER]
    for real, sfx, vmax, tiny, fabs in (("double", "f64", "DBL_MAX", "DBL_MIN", "fabs"),
                                         ("float", "f32", "FLT_MAX", "FLT_MIN", "fabsf")):
        out.append(template.replace("REAL_MAXV", vmax).replace("REAL_TINY", tiny).replace("REAL", real)
                   .replace("SFX", sfx).replace("FABS", fabs))
    return "\n".join(out)


def _kernel_cache_dirs() -> list[Path]:
    env = os.environ.get("FLIGHTSTACK_CACHE_DIR")
    dirs = [Path(env)] if env else []
    with contextlib.suppress(RuntimeError):  # no home directory
        dirs.append(Path.home() / ".cache" / "flightstack")
    dirs.append(Path(tempfile.gettempdir()) / f"flightstack-{os.getuid() if hasattr(os, 'getuid') else 'u'}")
    return dirs


def check_private(d: Path) -> None:
    """Refuse a cache directory that another user owns or may write to (a shared temp dir could otherwise
    hand us someone else's shared library)."""
    if not hasattr(os, "getuid"):
        return
    st = d.stat()
    if st.st_uid != os.getuid() or st.st_mode & 0o022:
        raise RuntimeError(f"cache dir {d} is not private (owner uid {st.st_uid}, mode {oct(st.st_mode & 0o777)})")


class KernelOffError(RuntimeError):
    """The kernel is switched off or no compiler exists (expected on some machines: logged at INFO)."""


def build_kernel() -> ctypes.CDLL:
    if os.environ.get(_KERNEL_ENV, "1").strip().lower() in ("0", "off", "false", "no"):
        raise KernelOffError(f"disabled by {_KERNEL_ENV}")
    cc = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    if not cc:
        raise KernelOffError("no C compiler (gcc / cc) on PATH")
    src = _kernel_source()
    key = hashlib.sha256("\0".join([src, cc, platform.machine(), *_KERNEL_CFLAGS]).encode()).hexdigest()[:16]
    errors = []
    for d in _kernel_cache_dirs():
        so = d / f"lemke_kernel_{key}.so"
        try:
            d.mkdir(mode=0o700, parents=True, exist_ok=True)
            check_private(d)
            if not so.exists():
                with tempfile.TemporaryDirectory(dir=d) as td:  # concurrent builders: atomic rename
                    c_file, tmp_so = Path(td) / "lemke_kernel.c", Path(td) / "lemke_kernel.so"
                    c_file.write_text(src)
                    p = subprocess.run([cc, *_KERNEL_CFLAGS, str(c_file), "-o", str(tmp_so), "-lm"],
                                       capture_output=True, text=True, timeout=120)
                    if p.returncode != 0:
                        raise RuntimeError(f"{cc} exited {p.returncode}: {p.stderr.strip()[-800:]}")
                    os.replace(tmp_so, so)
                log.debug("lemke: built CPU kernel %s", so)
            lib = ctypes.CDLL(str(so))
        except (OSError, RuntimeError, subprocess.SubprocessError) as e:
            errors.append(f"{d}: {e}")
            continue
        for sfx, real in (("f64", ctypes.c_double), ("f32", ctypes.c_float)):
            fn = getattr(lib, f"lemke_{sfx}")
            vp = ctypes.c_void_p
            fn.argtypes = [ctypes.c_int64, ctypes.c_int, vp, vp, vp, ctypes.c_int, real, real, real, ctypes.c_int,
                           vp, vp, vp, vp, vp]
            fn.restype = ctypes.c_int64
            fn = getattr(lib, f"dual_lcp_{sfx}")
            fn.argtypes = [ctypes.c_int64, ctypes.c_int, ctypes.c_int, vp, vp, vp, ctypes.c_double, ctypes.c_double,
                           vp, vp, vp, vp, vp, vp, vp, vp]
            fn.restype = None
            fn = getattr(lib, f"dual_post_{sfx}")
            fn.argtypes = [ctypes.c_int64, ctypes.c_int, ctypes.c_int, vp, vp, vp, ctypes.c_double, vp, vp, vp, vp,
                           vp, ctypes.c_double, vp, vp, vp, vp]
            fn.restype = None
            fn = getattr(lib, f"dual_solve_{sfx}")
            fn.argtypes = [ctypes.c_int64, ctypes.c_int, ctypes.c_int, vp, vp, vp, ctypes.c_double, ctypes.c_double,
                           vp, ctypes.c_int, real, real, real, ctypes.c_int, ctypes.c_int, ctypes.c_double,
                           ctypes.c_double, ctypes.c_double, vp, vp, vp, vp, vp, vp, vp, vp, vp, vp]
            fn.restype = ctypes.c_int64
        return lib
    raise RuntimeError("; ".join(errors))
