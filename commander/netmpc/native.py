"""Code compiled where it runs: the point functions' loops (pointwise.py) and condense.c.

Built by the system C compiler, for the host's own CPU when the compiler knows it
(-march=native: its FMA), else generic, and kept in an on-disk cache shared by every process
(``cache_dir``; keyed by the source, the compiler's command, flags and version, and the host),
so a flight's solver starts on libraries a ``swarm prepare`` or an earlier process built
instead of compiling for seconds beside its first ticks. What the cache lacks compiles in the
background (several at once: the linearisation's ~1.9 s beside the condensing's ~0.8 s on two
cores) in a temp dir in the cache, published by a rename (a concurrent process never loads half
a library) with its checksum beside it (a damaged file is compiled again, never loaded). An
unwritable cache compiles into a private temp dir per process (removed at exit, never the
operator's cwd); without a compiler the callers keep their interpreted / numpy paths.
"""

from __future__ import annotations

import ctypes
import functools
import glob
import hashlib
import json
import logging
import os
import platform
import shlex
import shutil
import signal
import subprocess
import tempfile
import time
from importlib import resources

import numpy as np

log = logging.getLogger(__name__)

FLAGS = (["-march=native"], [])  # the host tuning, tried in order (each caller sets its -O)
CACHE_ENV = "DQ_NET_MPC_CACHE"
_STALE_S = 86400.0  # a temp file this old is a killed compile's (removed when the cache is opened)
_DIR: list[tempfile.TemporaryDirectory] = []  # made on first use
_CONDENSE: list[Build] = []  # condense.c's build, started on first use ...
_KERNELS: list[ctypes.CDLL | None] = []  # ... and its library (None: no compiler)
_COMPILED: list[str] = []  # the libraries this process compiled ...
_CACHED: list[str] = []  # ... found in the cache ...
_MISSING: list[str] = []  # ... and could not build
_PTR = ctypes.c_void_p
_I = ctypes.c_int


def build_dir() -> str:
    """The private temp dir (an unwritable cache's compiles)."""
    if not _DIR:
        _DIR.append(tempfile.TemporaryDirectory(prefix="netmpc-jit-"))
    return _DIR[0].name


def cache_dir() -> str:
    """Where compiled libraries are kept: ``$DQ_NET_MPC_CACHE``, else
    ``$XDG_CACHE_HOME/dq-net-mpc/native``, else ``~/.cache/dq-net-mpc/native``."""
    if os.environ.get(CACHE_ENV):
        return os.path.abspath(os.path.expanduser(os.environ[CACHE_ENV]))
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(os.path.abspath(base), "dq-net-mpc", "native")


def compiled() -> tuple[str, ...]:
    """The libraries this process compiled (a cache hit adds nothing)."""
    return tuple(_COMPILED)


def cached() -> tuple[str, ...]:
    """The libraries this process loaded from the cache."""
    return tuple(_CACHED)


def missing() -> tuple[str, ...]:
    """The libraries no compiler built in this process (their interpreted / numpy paths run)."""
    return tuple(_MISSING)


def cache_writable() -> bool:
    """Whether this process's compiles go into ``cache_dir`` (else into its private temp dir)."""
    return _writable(cache_dir())


@functools.cache
def _writable(path: str) -> bool:
    """Whether compiles can be published in ``path`` (made if missing; warned once if not);
    clears killed compiles' temp files."""
    try:
        os.makedirs(path, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".probe-", suffix=".tmp")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        log.warning("native code cache %s is not writable (%s): compiling into a temp dir of this "
                    "process", path, exc)
        return False
    now = time.time()
    for stale in glob.glob(os.path.join(path, ".*.tmp")):
        try:
            if now - os.stat(stale).st_mtime > _STALE_S:
                shutil.rmtree(stale, ignore_errors=True)
        except OSError:
            pass
    return True


@functools.cache
def compiler_version(cc: tuple[str, ...]) -> str:
    """``cc --version``'s first line ('' when it does not run): part of the cache key."""
    try:
        out = subprocess.run([*cc, "--version"], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError) as exc:
        log.debug("%s --version failed: %s", shlex.join(cc), exc)
        return ""
    lines = out.stdout.strip().splitlines()
    return lines[0].strip() if out.returncode == 0 and lines else ""


@functools.cache
def _cpu() -> str:
    """The host CPU's identity (model and feature flags): -march=native code is for it alone."""
    try:
        with open("/proc/cpuinfo") as f:
            info = f.read()
    except OSError:
        return platform.processor()
    keep: dict[str, str] = {}
    for line in info.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key in ("model name", "flags", "features", "cpu part", "isa") and key not in keep:
            keep[key] = " ".join(value.split())
    return hashlib.sha256(json.dumps(sorted(keep.items())).encode()).hexdigest()[:16]


def cache_key(src: str, cmd: list[str], version: str) -> str:
    """The key of ``src`` compiled by ``cmd`` (its output and source paths left out) with a
    compiler of ``version``, on this host."""
    host = [platform.system(), platform.machine()]
    if any("native" in a for a in cmd):
        host.append(_cpu())
    text = json.dumps([hashlib.sha256(src.encode()).hexdigest(), cmd, version, host])
    return hashlib.sha256(text.encode()).hexdigest()[:20]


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
        log.warning("no compiled condensing; numpy runs it")
        return None
    lib.condense.argtypes = [_I, _I, _I, _PTR, _I] + [_PTR] * 13 + [_I, _PTR, _PTR]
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


COMPILE_TIMEOUT = 120.0  # s: one compile (a local problem's kernel is ~70 s of an idle core)
_OUT, _SRC = "<out>", "<src>"  # the command's paths, in the cache key's copy of it


class Build:
    """C source as a library: the cache's (``cache_dir``) when it holds one for any of the flags
    (in their order), else compiled by a compiler process started now (the flags tried in order)
    and published in the cache; loaded by ``library``."""

    def __init__(self, src: str, name: str, opt: str = "-O3") -> None:
        self.name, self.done, self._src = name, False, src
        cc = tuple(shlex.split(os.environ.get("CC", "cc"))) or ("cc",)
        if os.sep in cc[0]:  # (the compiler runs in its job's dir)
            cc = (os.path.abspath(cc[0]), *cc[1:])
        version = compiler_version(cc)
        self._dir = cache_dir()
        self._plans: list[tuple[list[str], str]] = []  # (command template, its library in the cache)
        for flags in FLAGS:
            cmd = [*cc, opt, *flags, "-shared", "-fPIC", "-o", _OUT, _SRC, "-lm"]
            self._plans.append((cmd, os.path.join(self._dir, f"{name}-{cache_key(src, cmd, version)}.so")))
        self._todo = list(self._plans)
        self._lib: ctypes.CDLL | None = None
        self.failure = ""  # why no compile succeeded (the last one's error), for the warning
        self._proc: subprocess.Popen | None = None
        self._job: _Job | None = None
        self._hit = next((path for _, path in self._plans if os.path.isfile(path)), None)
        if self._hit is None:
            self._start()

    def _start(self) -> None:
        """The next flags' compile, in a temp dir in the cache (else in the private dir)."""
        self._proc = self._job = None
        while self._todo:
            cmd, final = self._todo.pop(0)
            job = self._job_for(cmd, final)
            if job is None:
                self.failure = "its source could not be written for the compiler"
                break
            # (names relative to the compile's dir: the library's bytes do not depend on where)
            argv = [job.stem + ".so" if a == _OUT else job.stem + ".c" if a == _SRC else a for a in cmd]
            try:
                # (its own process group: a timeout kills the compiler's own children too, which
                # would otherwise hold its stderr open until they finish)
                self._proc = subprocess.Popen(argv, cwd=job.dir, stdout=subprocess.DEVNULL,
                                              stderr=subprocess.PIPE, text=True, start_new_session=True)
            except OSError as exc:
                log.debug("compiling %s with %s failed: %s", self.name, argv, exc)
                self.failure = f"{argv[0]}: {exc}"
                job.clear()
                continue
            self._job = job
            return

    def _job_for(self, cmd: list[str], final: str) -> _Job | None:
        """The compile's source written out: in a temp dir beside its place in the cache when that
        is writable, else in the private dir (None: neither is)."""
        stem = os.path.basename(final)[:-len(".so")]
        if _writable(self._dir):
            try:
                return _Job(cmd, tempfile.mkdtemp(dir=self._dir, prefix=f".{stem}-", suffix=".tmp"), stem,
                            self._src, final)
            except OSError as exc:
                log.warning("cannot compile %s in the cache (%s): into a temp dir of this process",
                            self.name, exc)
        try:
            return _Job(cmd, tempfile.mkdtemp(dir=build_dir(), prefix=f"{stem}-"), stem, self._src, "")
        except OSError as exc:
            log.warning("cannot write %s's source for the compiler: %s", self.name, exc)
            return None

    def ready(self) -> bool:
        """Whether ``library`` returns without waiting: found in the cache, compiled (or
        failed) already."""
        return self.done or self._hit is not None or self._proc is None or self._proc.poll() is not None

    def library(self) -> ctypes.CDLL | None:
        """The library, once found or the compiler is done; None when no flags compile it (the
        caller says what runs instead)."""
        while not self.done:
            if self._hit is not None:
                hit, self._hit = self._hit, None
                try:  # (a damaged library that loads could still crash the process: checked first)
                    if not _intact(hit):
                        raise OSError("its checksum does not match")
                    self._lib, self.done = ctypes.CDLL(hit), True
                except OSError as exc:
                    log.warning("cached %s does not load (%s): compiling it again", hit, exc)
                    self._todo = list(self._plans)
                    self._start()
                    continue
                _CACHED.append(self.name)
                log.debug("%s from the cache: %s", self.name, hit)
                break
            if self._proc is None or self._job is None:
                self.done = True
                _MISSING.append(self.name)
                log.warning("%s not compiled: %s", self.name, self.failure or "no C compiler found")
                break
            try:
                err = self._proc.communicate(timeout=COMPILE_TIMEOUT)[1]
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(self._proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                err = self._proc.communicate()[1] + f" (timed out after {COMPILE_TIMEOUT:g} s)"
                self._todo.clear()  # (the machine is slow, not the flags: no other flags tried)
            job = self._job
            if self._proc.returncode == 0:
                lib = job.publish(self.name)
                if lib is not None:
                    self._lib, self.done = lib, True
                    _COMPILED.append(self.name)
                    log.info("compiled %s in %.2f s (%s)%s", self.name, time.perf_counter() - job.t0,
                             shlex.join(job.cmd[:-6]), f", cached as {job.final}" if job.final else "")
                    break
            else:
                log.debug("compiling %s failed: %s", self.name, err.strip())
                last = (err.strip().splitlines() or [f"exit status {self._proc.returncode}"])[-1]
                self.failure = f"{shlex.join(job.cmd[:2])}: {last}"
            job.clear()
            self._start()
        return self._lib


class _Job:
    """One compile: its command template, its dir (``stem``.c written there now, ``stem``.so
    the compiler's), its place in the cache ('': none) and its start."""

    def __init__(self, cmd: list[str], where: str, stem: str, src: str, final: str) -> None:
        self.cmd, self.dir, self.stem, self.final = cmd, where, stem, final
        self.out = os.path.join(where, stem + ".so")
        try:
            with open(os.path.join(where, stem + ".c"), "w") as f:
                f.write(src)
        except OSError:
            self.clear()
            raise
        self.t0 = time.perf_counter()

    def clear(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)

    def publish(self, name: str) -> ctypes.CDLL | None:
        """The compiled library loaded, renamed into the cache first (None: it does not load)."""
        path = self.out
        if self.final:
            try:
                digest = _digest(self.out)
                os.replace(self.out, self.final)
                path = self.final
                _write_atomically(self.final + _SUM, digest, self.out + _SUM)
            except OSError as exc:
                log.warning("cannot keep %s in the cache (%s): this process's copy only", name, exc)
        try:
            lib = ctypes.CDLL(path)
        except OSError as exc:
            log.warning("compiled %s does not load: %s", name, exc)
            _remove(path, path + _SUM)
            lib = None
        if self.final:  # (the private dir's go at exit; a loaded library's file can go)
            self.clear()
        return lib


_SUM = ".sha256"  # a library's checksum, beside it


def _digest(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def _intact(path: str) -> bool:
    """Whether the library at ``path`` is the one its compile wrote (its checksum file says so)."""
    try:
        with open(path + _SUM) as f:
            return f.read().strip() == _digest(path)
    except OSError:
        return False


def _write_atomically(path: str, text: str, tmp: str) -> None:
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def _remove(*paths: str) -> None:
    for p in paths:
        try:
            os.unlink(p)
        except OSError:
            pass


def ptr(a: np.ndarray) -> int:
    """The address of ``a``'s first element (C-contiguous float64 / int32 callers' arrays)."""
    return a.ctypes.data
