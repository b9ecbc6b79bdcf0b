"""Code compiled where it runs: CasADi's JIT of the linearisation and the condensing's C loops.

Both are built by the system C compiler in one private temp dir per process (removed at exit,
never the operator's cwd), for the host's own CPU when the compiler knows it (-march=native:
its FMA), else generic; without a compiler the callers keep their interpreted / numpy paths.
"""

from __future__ import annotations

import ctypes
import logging
import os
import shlex
import subprocess
import tempfile
from importlib import resources

import numpy as np

log = logging.getLogger(__name__)

FLAGS = (["-march=native"], [])  # the host tuning, tried in order (each caller sets its -O)
_DIR: list[tempfile.TemporaryDirectory] = []  # made on first use
_KERNELS: list[ctypes.CDLL | None] = []  # loaded on first use (None: no compiler)
_PTR = ctypes.c_void_p
_I = ctypes.c_int


def build_dir() -> str:
    if not _DIR:
        _DIR.append(tempfile.TemporaryDirectory(prefix="netmpc-jit-"))
    return _DIR[0].name


def kernels() -> ctypes.CDLL | None:
    """condense.c's functions (``condense``, ``column_spread``, ``pair_rows``, ``box_rows``,
    ``kron_matvec``, ``offset_matvec``, ``kron_pcg``) with their signatures; None when no flags
    compile it (logged once)."""
    if not _KERNELS:
        _KERNELS.append(_compile())
    return _KERNELS[0]


def compile_source(src: str, name: str, opt: str = "-O3") -> ctypes.CDLL | None:
    """C source compiled to a library in the build dir and loaded; None when no flags compile
    it (the caller says what runs instead)."""
    path = os.path.join(build_dir(), name + ".c")
    out = os.path.join(build_dir(), name + ".so")
    with open(path, "w") as f:
        f.write(src)
    cc = shlex.split(os.environ.get("CC", "cc"))
    for flags in FLAGS:
        cmd = [*cc, opt, *flags, "-shared", "-fPIC", "-o", out, path, "-lm"]
        try:
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        except (OSError, subprocess.TimeoutExpired) as exc:
            log.debug("compiling %s with %s failed: %s", name, flags, exc)
            continue
        if done.returncode == 0:
            return ctypes.CDLL(out)
        log.debug("compiling %s with %s failed: %s", name, flags, done.stderr.strip())
    return None


def _compile() -> ctypes.CDLL | None:
    lib = compile_source(resources.files(__package__).joinpath("condense.c").read_text(), "condense")
    if lib is None:
        log.warning("no compiled condensing (no working C compiler); numpy runs it")
        return None
    lib.condense.argtypes = [_I, _I, _I, _PTR, _I] + [_PTR] * 13 + [_I]
    lib.condense.restype = None
    lib.column_spread.argtypes = [_I, _I, _I, _PTR, ctypes.c_ssize_t, ctypes.c_ssize_t, _PTR, _PTR]
    lib.column_spread.restype = None
    lib.pair_rows.argtypes = [_I, _I, _I] + [_PTR] * 5
    lib.pair_rows.restype = _I
    lib.box_rows.argtypes = [_I, _I, _I] + [_PTR] * 5
    lib.box_rows.restype = ctypes.c_double
    lib.kron_matvec.argtypes = [_I, _I, _I, _PTR, ctypes.c_ssize_t, ctypes.c_ssize_t, _PTR,
                                ctypes.c_double] + [_PTR] * 4
    lib.kron_matvec.restype = None
    lib.offset_matvec.argtypes = [_I, _I, _I, _I, _PTR, ctypes.c_ssize_t, ctypes.c_ssize_t, _PTR, _PTR,
                                  ctypes.c_ssize_t]
    lib.offset_matvec.restype = None
    lib.kron_pcg.argtypes = [_I, _I, _I, _PTR, ctypes.c_ssize_t, ctypes.c_ssize_t, _PTR, ctypes.c_double] + \
        [_PTR] * 5 + [ctypes.c_double, ctypes.c_double, _I] + [_PTR] * 3
    lib.kron_pcg.restype = _I
    return lib


def ptr(a: np.ndarray) -> int:
    """The address of ``a``'s first element (C-contiguous float64 / int32 callers' arrays)."""
    return a.ctypes.data
