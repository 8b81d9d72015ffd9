"""Generating C from CasADi, compiling it once and loading it: the one place that does it.

Two ways of running CasADi Functions as native code live here:

* :func:`jit_options` — CasADi's own JIT (``"jit": True`` with the 'shell'
  compiler), used by Functions that CasADi evaluates itself (the studies'
  blocks, the DP tables);
* :func:`compile_shared` + :func:`load_library` — C written by CasADi's code
  generator plus a hand-written loop (the backward cycle kernel, the forward
  simulator), compiled to a shared library and called with :mod:`ctypes`.

A library is compiled once and cached on disk, in ``$OPTIKIT_CACHE_DIR`` or
else ``<temp folder>/optikit-<user id>``, under a name keyed by the SHA-1 of
the C source, the compiler flags and the compiler's path, so a new process
with the same source loads it without running the compiler.  The compiler
writes to a private temporary name that is renamed into place when complete
(``os.replace`` is atomic): concurrent processes never load a half-written
file, and the last of two simultaneous compilations of the same source simply
replaces an identical file.

A source may come as several translation units (a sequence of C texts): they
are compiled to objects side by side, one compiler process each (the machine's
cores work at once: the forward simulator's step and its lean twin are two
units of up to 0.25 MB each), and linked into one library.  Their numbers are
those of one unit: no link-time optimisation, no ``-ffast-math``.

When no compiler works, :func:`compile_shared` warns (``RuntimeWarning``) and
returns None; callers then run the same Functions in CasADi's virtual machine.
"""

from __future__ import annotations

import atexit
import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings

__all__ = ["jit_available", "jit_options", "compiler", "cache_dir", "compile_shared", "load_library",
           "COMPILE_FLAGS"]

#: Flags of every shared library compiled here (position-independent, optimised, IEEE arithmetic kept:
#: no -ffast-math, so the compiled code gives the virtual machine's numbers).
COMPILE_FLAGS = ("-O3", "-fPIC", "-shared")

#: Sources (all their units) longer than this compile with -O1 instead of -O3: a split-map forward step is
#: about 0.5 MB of straight-line C, which -O3 takes 12 s to compile and -O1 7 s as one unit (3.5 s as its two
#: units side by side), for the same numbers (no -ffast-math, no FMA on the baseline x86-64 target: every
#: optimisation level keeps IEEE results). [characters]
LARGE_SOURCE_CHARS = 300_000


def compile_flags(code) -> tuple[str, ...]:
    """The flags of one compilation: :data:`COMPILE_FLAGS`, with -O1 for a large source (all its units)."""
    if sum(len(u) for u in _units(code)) > LARGE_SOURCE_CHARS:
        return ("-O1",) + COMPILE_FLAGS[1:]
    return COMPILE_FLAGS

#: Time allowed for one compilation. [s]
COMPILE_TIMEOUT_S = 600.0


def compiler() -> str | None:
    """Path of the C compiler used (``gcc``, else ``cc``), None when neither is on the PATH."""
    return shutil.which("gcc") or shutil.which("cc")


def jit_available() -> bool:
    """True when a C compiler is on the PATH for CasADi's JIT ('shell' compiler)."""
    return compiler() is not None


_JIT_DIR: str | None = None


def _jit_dir() -> str:
    """A private temporary folder for the C files of CasADi's JIT, removed at exit."""
    global _JIT_DIR
    if _JIT_DIR is None or not os.path.isdir(_JIT_DIR):
        _JIT_DIR = tempfile.mkdtemp(prefix=f"optikit-jit-{os.getpid()}-")
        atexit.register(shutil.rmtree, _JIT_DIR, True)
    return _JIT_DIR


def jit_options() -> dict:
    """Options compiling a CasADi Function to C with the system compiler ({} when there is none).

    Sources and objects go to a per-process temporary folder removed at exit
    (CasADi's own clean-up would run after that and warn, so it is off).
    """
    if not jit_available():
        return {}
    return {"jit": True, "compiler": "shell", "jit_cleanup": False,
            "jit_options": {"flags": ["-O3"], "verbose": False, "cleanup": False, "directory": _jit_dir() + os.sep}}


def cache_dir() -> str:
    """The folder of compiled libraries, created if needed.

    ``$OPTIKIT_CACHE_DIR`` when set, else ``optikit-<user id>`` in the
    temporary folder (one per user: another user's files are never loaded).
    """
    user = os.getuid() if hasattr(os, "getuid") else os.environ.get("USERNAME", "user")
    d = os.environ.get("OPTIKIT_CACHE_DIR") or os.path.join(tempfile.gettempdir(), f"optikit-{user}")
    os.makedirs(d, exist_ok=True)
    return d


def _units(code) -> tuple[str, ...]:
    """The translation units of ``code`` (one C text, or a sequence of them)."""
    return (code,) if isinstance(code, str) else tuple(code)


def _library_path(code, name: str, cc: str) -> str:
    digest = hashlib.sha1("\0".join((*_units(code), " ".join(compile_flags(code)), cc)).encode()).hexdigest()[:20]
    return os.path.join(cache_dir(), f"{name}_{digest}.so")


def _run_compilers(cc: str, units: tuple[str, ...], tmp: str) -> None:
    """Compile ``units`` into the shared library ``tmp``: one process for one unit, else one object per unit
    compiled side by side and a link.  Raises RuntimeError with the compiler's message."""
    stem = tmp[:-3]
    srcs = [f"{stem}_{i}.c" for i in range(len(units))]
    objs = [f"{stem}_{i}.o" for i in range(len(units))]
    try:
        for src, unit in zip(srcs, units):
            with open(src, "w") as fh:
                fh.write(unit)
        flags = compile_flags(units)
        if len(units) == 1:
            jobs = [[cc, *flags, "-o", tmp, srcs[0], "-lm"]]
        else:
            jobs = [[cc, *[f for f in flags if f != "-shared"], "-c", "-o", o, s] for s, o in zip(srcs, objs)]
        procs = [subprocess.Popen(j, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for j in jobs]
        errs = []
        for proc in procs:
            try:
                _, err = proc.communicate(timeout=COMPILE_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate()
                raise
            if proc.returncode != 0:
                errs.append(err.strip()[:500] or f"exit code {proc.returncode}")
        if errs:
            raise RuntimeError("; ".join(errs))
        if len(units) > 1:
            proc = subprocess.run([cc, "-shared", "-o", tmp, *objs, "-lm"], capture_output=True, text=True,
                                  timeout=COMPILE_TIMEOUT_S)
            if proc.returncode != 0:
                raise RuntimeError(proc.stderr.strip()[:500] or f"exit code {proc.returncode}")
    finally:
        for f in (*srcs, *objs):
            if os.path.exists(f):
                os.remove(f)


def compile_shared(code, name: str) -> str | None:
    """Compile C source ``code`` to a shared library once; return its path.

    Parameters
    ----------
    code
        Complete C source (CasADi's generated code and the caller's loop), or a sequence of translation
        units that together make it (compiled side by side, then linked).
    name
        Prefix of the file name (letters, digits, ``_``), e.g. ``'bwd_kernel'``.

    Returns
    -------
    str or None
        Path of the library in :func:`cache_dir` (reused when it exists); None,
        with a ``RuntimeWarning`` naming the reason, when there is no compiler or
        the compilation fails.
    """
    cc = compiler()
    if cc is None:
        warnings.warn(f"optikit: no C compiler (gcc or cc) on the PATH for '{name}'; running in CasADi's "
                      "virtual machine instead (same numbers, slower)", RuntimeWarning, stacklevel=2)
        return None
    try:
        lib = _library_path(code, name, cc)
        if os.path.exists(lib):
            return lib
        fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(lib)[:-3]}_", suffix=".so", dir=os.path.dirname(lib))
        os.close(fd)
        try:
            _run_compilers(cc, _units(code), tmp)
            os.chmod(tmp, 0o755)
            os.replace(tmp, lib)  # atomic: concurrent processes never load a half-written file
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)
        return lib
    except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
        warnings.warn(f"optikit: compiling '{name}' failed ({exc}); running in CasADi's virtual machine instead "
                      "(same numbers, slower)", RuntimeWarning, stacklevel=2)
        return None


def load_library(code, name: str) -> ctypes.CDLL | None:
    """:func:`compile_shared` then load with :mod:`ctypes` (None, with a warning, when either fails).

    Functions called through a ``ctypes.CDLL`` release the GIL, so two Python
    threads can run compiled loops on two cores.
    """
    path = compile_shared(code, name)
    if path is None:
        return None
    try:
        return ctypes.CDLL(path)
    except OSError as exc:
        warnings.warn(f"optikit: loading '{path}' failed ({exc}); running in CasADi's virtual machine instead",
                      RuntimeWarning, stacklevel=2)
        return None
