"""The compiled-code cache (commander/netmpc/native.py): shared by processes, robust to a
damaged file, an unwritable place and concurrent compiles."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from commander.netmpc import native

# a real tick of the hexagon mission (every point function and the condensing), and what this
# process compiled or found
_TICK = """
import json
from commander.mission import load_mission
from commander.netmpc import NetMpc, native
m = load_mission("hexagon")
mpc = NetMpc(m.mpc_config(), m.graph.adjacency, m.graph.pinned, list(m.ids))
x_ref, u_ref = m.reference(0.0, m.horizon, m.ts)
r = mpc.tick(x_ref[:, 0], x_ref, u_ref, 0.0)
print(json.dumps({"ok": bool(r.ok), "status": r.status, "compiled": native.compiled(),
                  "cached": native.cached(), "missing": native.missing()}))
"""

# a small library through the same path (fast to compile): its function's value and the names
_SMALL = """
import ctypes, json, logging, sys
logging.basicConfig(level=logging.DEBUG)
from commander.netmpc import native
lib = native.Build("double twice(double x) { return 2.0 * x; }", "twice", "-O1").library()
value = None
if lib is not None:
    lib.twice.restype, lib.twice.argtypes = ctypes.c_double, [ctypes.c_double]
    value = lib.twice(21.0)
print(json.dumps({"value": value, "compiled": native.compiled(), "cached": native.cached()}))
"""


def _child(code: str, cache: Path, cwd: Path, **env: str) -> tuple[dict, str]:
    out = subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=180,
                         env={**os.environ, native.CACHE_ENV: str(cache), **env})
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1]), out.stderr


def test_a_second_process_compiles_nothing(tmp_path):
    cache = tmp_path / "cache"
    first, _ = _child(_TICK, cache, tmp_path)
    assert first["ok"], first
    assert "condense" in first["compiled"] and any(n.startswith("pw_dq_lin_e") for n in first["compiled"])
    assert first["cached"] == [] and first["missing"] == []
    libs = sorted(p.name for p in cache.iterdir())
    assert len(libs) == 2 * len(first["compiled"]) and not any(n.startswith(".") for n in libs)  # (no temps)
    assert sorted(p.stem for p in cache.glob("*.so.sha256")) == sorted(p.name for p in cache.glob("*.so"))
    second, _ = _child(_TICK, cache, tmp_path)
    assert second["ok"], second
    assert second["compiled"] == [] and sorted(second["cached"]) == sorted(first["compiled"])
    assert sorted(p.name for p in cache.iterdir()) == libs
    assert list(tmp_path.iterdir()) == [cache]  # (nothing in the cwd)


def test_a_damaged_cached_library_is_rebuilt(tmp_path):
    cache = tmp_path / "cache"
    first, _ = _child(_SMALL, cache, tmp_path)
    assert first == {"value": 42.0, "compiled": ["twice"], "cached": []}
    (lib,) = cache.glob("*.so")
    data = lib.read_bytes()
    lib.write_bytes(data[: len(data) // 2])  # (as a compile cut off mid-write would have left it)
    second, err = _child(_SMALL, cache, tmp_path)
    assert second == first and "does not load" in err and "compiling it again" in err, err
    assert lib.read_bytes() == data  # the good library back in its place ...
    third, _ = _child(_SMALL, cache, tmp_path)
    assert third == {"value": 42.0, "compiled": [], "cached": ["twice"]}  # ... and found there


def test_an_unwritable_cache_compiles_in_the_process(tmp_path):
    # under a regular file: no directory can be made there, even by root
    blocker = tmp_path / "blocker"
    blocker.write_text("")
    cache = blocker / "cache"
    res, err = _child(_TICK, cache, tmp_path)
    assert res["ok"] and "condense" in res["compiled"] and res["missing"] == [], res
    assert "not writable" in err and "Traceback" not in err, err
    assert list(tmp_path.iterdir()) == [blocker] and blocker.read_text() == ""


def test_concurrent_processes_share_one_library(tmp_path):
    cache = tmp_path / "cache"
    env = {**os.environ, native.CACHE_ENV: str(cache)}
    procs = [subprocess.Popen([sys.executable, "-c", _SMALL], cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(3)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), [e for _, e in outs]
    assert all(json.loads(o.strip().splitlines()[-1])["value"] == 42.0 for o, _ in outs)
    assert sorted(p.suffix for p in cache.iterdir()) == [".sha256", ".so"]  # one library, no temp file


def test_the_key_names_the_source_command_compiler_and_host():
    cmd = ["cc", "-O2", "-march=native", "-shared"]
    key = native.cache_key("int f(void) { return 1; }", cmd, "cc 12.2.0")
    assert key == native.cache_key("int f(void) { return 1; }", list(cmd), "cc 12.2.0")
    assert len({key, native.cache_key("int f(void) { return 2; }", cmd, "cc 12.2.0"),
                native.cache_key("int f(void) { return 1; }", ["cc", "-O2", "-shared"], "cc 12.2.0"),
                native.cache_key("int f(void) { return 1; }", ["clang", *cmd[1:]], "cc 12.2.0"),
                native.cache_key("int f(void) { return 1; }", cmd, "cc 13.1.0")}) == 5


def test_the_cache_dir_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv(native.CACHE_ENV, str(tmp_path / "a"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert native.cache_dir() == str(tmp_path / "a")
    monkeypatch.delenv(native.CACHE_ENV)
    assert native.cache_dir() == str(tmp_path / "x" / "dq-net-mpc" / "native")
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert native.cache_dir() == str(tmp_path / "home" / ".cache" / "dq-net-mpc" / "native")
