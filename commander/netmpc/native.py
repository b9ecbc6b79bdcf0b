"""Code compiled where it runs: the point functions' loops (pointwise.py) and condense.c.

Built by the system C compiler in one private temp dir per process (removed at exit, never
the operator's cwd), in the background (several compile at once: the linearisation's ~1.9 s
beside the condensing's ~0.8 s on two cores), for the host's own CPU when the compiler knows
it (-march=native: its FMA), else generic; without a compiler the callers keep their
interpreted / numpy paths.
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
_CONDENSE: list[Build] = []  # condense.c's build, started on first use ...
_KERNELS: list[ctypes.CDLL | None] = []  # ... and its library (None: no compiler)
_PTR = ctypes.c_void_p
_I = ctypes.c_int


def build_dir() -> str:
    if not _DIR:
        _DIR.append(tempfile.TemporaryDirectory(prefix="netmpc-jit-"))
    return _DIR[0].name


def kernels() -> ctypes.CDLL | None:
    """condense.c's functions (``condense``, ``column_spread``, ``pair_rows``, ``box_rows``,
    ``kron_matvec``, ``offset_matvec``, ``kron_pcg``, ``block_factor``, ``block_solve``) with their
    signatures; None when no flags compile it (logged once)."""
    if not _KERNELS:
        start_kernels()
        _KERNELS.append(_signed(_CONDENSE[0].library()))
    return _KERNELS[0]


def start_kernels() -> None:
    """Start compiling condense.c (``kernels`` waits for it)."""
    if not _CONDENSE:
        _CONDENSE.append(Build(resources.files(__package__).joinpath("condense.c").read_text(), "condense"))


def _signed(lib: ctypes.CDLL | None) -> ctypes.CDLL | None:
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
    lib.block_factor.argtypes = [_I, _PTR, _PTR, _PTR, _I] + [_PTR] * 4
    lib.block_factor.restype = _I
    lib.block_solve.argtypes = [_I, _I, _I] + [_PTR] * 7
    lib.block_solve.restype = None
    return lib


class Build:
    """C source compiled to a library in the build dir by a compiler process started now (the
    flags tried in order), loaded by ``library``."""

    def __init__(self, src: str, name: str, opt: str = "-O3") -> None:
        self.name, self.done = name, False
        path, self._out = (os.path.join(build_dir(), name + ext) for ext in (".c", ".so"))
        with open(path, "w") as f:
            f.write(src)
        cc = shlex.split(os.environ.get("CC", "cc"))
        self._cmds = [[*cc, opt, *flags, "-shared", "-fPIC", "-o", self._out, path, "-lm"] for flags in FLAGS]
        self._lib: ctypes.CDLL | None = None
        self._proc: subprocess.Popen | None = None
        self._start()

    def _start(self) -> None:
        while self._cmds:
            cmd = self._cmds.pop(0)
            try:
                self._proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                              text=True)
                return
            except OSError as exc:
                log.debug("compiling %s with %s failed: %s", self.name, cmd, exc)
        self._proc = None

    def library(self) -> ctypes.CDLL | None:
        """The library, once the compiler is done; None when no flags compile it (the caller
        says what runs instead)."""
        while not self.done:
            if self._proc is None:
                self.done = True
                break
            try:
                err = self._proc.communicate(timeout=120)[1]
            except subprocess.TimeoutExpired:
                self._proc.kill()
                err = self._proc.communicate()[1] + " (timed out)"
            if self._proc.returncode == 0:
                self._lib, self.done = ctypes.CDLL(self._out), True
            else:
                log.debug("compiling %s failed: %s", self.name, err.strip())
                self._start()
        return self._lib


def ptr(a: np.ndarray) -> int:
    """The address of ``a``'s first element (C-contiguous float64 / int32 callers' arrays)."""
    return a.ctypes.data
