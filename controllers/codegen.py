"""casadi functions compiled to C and called through ctypes on numpy buffers.

Calling a casadi ``Function`` from Python converts every numpy argument to a ``DM`` and every
result back (about 40 us each with casadi 3.8, more than the evaluation itself). Here the
function is generated to C with casadi's ``CodeGenerator``, compiled with the system's C
compiler into a shared library (cached on disk by a hash of its parameters and the sources that
build it, or of the function itself), and called through its C interface with preallocated
numpy buffers: a few microseconds of overhead per call.

The C is compiled with :data:`CFLAGS`: ``-ffp-contract=off`` keeps every multiply and add a
separate, correctly rounded operation (GCC contracts ``a * b + c`` into a fused multiply-add
wherever the target has one, arm64 for example, which rounds once instead of twice), so that
the library computes what casadi's expression graph says, operation for operation, on every
machine. The flags and the compiler are part of the cache key: a library built otherwise is
never reused.

Without a C compiler, or if compiling fails, :func:`cached_function` returns a wrapper around the
interpreted casadi function with the same call signature, and logs this once.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import logging
import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
log = logging.getLogger(__name__)
_warned = False

#: Flags of every compiled library (besides ``-fPIC -shared``, the sources and ``-lm``):
#: optimised, no fused multiply-adds (``-ffp-contract=off``, GCC and clang) and none of the
#: value-changing optimisations (``-fno-fast-math``), whatever the compiler's defaults.
CFLAGS = ("-O2", "-ffp-contract=off", "-fno-fast-math")


def warn_once(message: str, *args: object) -> None:
    """Log a warning about the compiled path once per process (the first of them)."""
    global _warned
    if not _warned:
        log.warning(message, *args)
        _warned = True


def c_compiler() -> str | None:
    """The C compiler to use: ``$CC``, else ``gcc``, else ``cc`` on the PATH (or None)."""
    return os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")


def cache_folder() -> Path:
    """Folder of compiled functions: ``$PLATOON_COSIM_CACHE/casadi``."""
    base = os.environ.get("PLATOON_COSIM_CACHE")
    return (Path(base) if base else Path.home() / ".cache" / "platoon-cosim") / "casadi"


class InterpretedFunction:
    """A casadi Function called with numpy arrays, returning dense numpy arrays."""

    compiled = False

    def __init__(self, fun: Any) -> None:
        self.fun = fun
        self._shapes = [fun.size_out(i) for i in range(fun.n_out())]

    def __call__(self, *args: FloatArray) -> list[FloatArray]:
        """Evaluate; matrices come back with the function's output shapes."""
        out = self.fun(*args)
        out = out if isinstance(out, tuple | list) else [out]
        return [
            np.asarray(o.full(), dtype=float).reshape(s, order="F")
            for o, s in zip(out, self._shapes, strict=True)
        ]


class CompiledFunction:
    """A casadi Function compiled to C, evaluated through ctypes on preallocated buffers.

    Outputs must be dense (wrap them in ``casadi.densify``); they are returned as arrays of the
    function's output shapes, which are reused by the next call (copy them to keep them).
    """

    compiled = True

    def __init__(self, fun: Any, library: Path) -> None:
        meta = fun if isinstance(fun, dict) else function_meta(fun)
        name = meta["name"]
        self._lib = ctypes.CDLL(str(library))
        int_t = ctypes.c_longlong  # casadi_int
        real_p = ctypes.POINTER(ctypes.c_double)
        work = getattr(self._lib, f"{name}_work")
        work.argtypes = [ctypes.POINTER(int_t)] * 4
        sz = [int_t() for _ in range(4)]
        if work(*[ctypes.byref(s) for s in sz]) != 0:
            raise OSError(f"{name}_work failed")
        sz_arg, sz_res, sz_iw, sz_w = (int(s.value) for s in sz)
        self._f = getattr(self._lib, name)
        self._f.argtypes = [
            ctypes.POINTER(real_p),
            ctypes.POINTER(real_p),
            ctypes.POINTER(int_t),
            real_p,
            ctypes.c_int,
        ]
        self._f.restype = ctypes.c_int
        self._inputs = [np.zeros(n) for n in meta["nnz_in"]]
        self._outputs = [np.zeros(int(np.prod(shape))) for shape in meta["size_out"]]
        if meta["dense_out"] is not True:
            raise ValueError(f"an output of {name} is sparse: wrap it in casadi.densify")
        self._shapes = [tuple(shape) for shape in meta["size_out"]]
        self._arg = (real_p * max(sz_arg, len(self._inputs)))()
        self._res = (real_p * max(sz_res, len(self._outputs)))()
        for i, buf in enumerate(self._inputs):
            self._arg[i] = buf.ctypes.data_as(real_p)
        for i, buf in enumerate(self._outputs):
            self._res[i] = buf.ctypes.data_as(real_p)
        self._iw = (int_t * max(sz_iw, 1))()
        self._w = np.zeros(max(sz_w, 1))
        self._w_p = self._w.ctypes.data_as(real_p)
        self._views = [
            buf.reshape(shape, order="F")
            for buf, shape in zip(self._outputs, self._shapes, strict=True)
        ]

    def __call__(self, *args: FloatArray) -> list[FloatArray]:
        """Evaluate on numpy inputs (flattened column-major into the input buffers)."""
        for buf, a in zip(self._inputs, args, strict=True):
            buf[:] = a if a.ndim == 1 else np.ravel(a, order="F")
        if self._f(self._arg, self._res, self._iw, self._w_p, 0) != 0:
            raise RuntimeError("compiled casadi function failed")
        return self._views


def function_meta(fun: Any) -> dict[str, Any]:
    """What :class:`CompiledFunction` needs of a casadi Function besides its library."""
    return {
        "name": fun.name(),
        "nnz_in": [int(fun.nnz_in(i)) for i in range(fun.n_in())],
        "size_out": [list(fun.size_out(i)) for i in range(fun.n_out())],
        "dense_out": all(fun.nnz_out(i) == fun.numel_out(i) for i in range(fun.n_out())),
    }


def cached_library(
    name: str,
    key: tuple[Any, ...],
    build: Callable[[], list[Any]],
    *,
    modules: tuple[Path, ...] = (),
    sources: tuple[Path, ...] = (),
) -> tuple[Path, list[dict[str, Any]]]:
    """The library of the functions ``build()`` returns, found by ``key`` without building them.

    Building casadi's expression graphs (and eliminating their common subexpressions) takes
    most of a second for the NMPC: on a cache hit nothing is built. The cache entry is named by
    a hash of ``key`` (the parameters the functions depend on, as ``repr``), of the text of
    ``modules`` (the Python files that build them), of ``sources`` (C files compiled in), of
    this module, of the compiler and :data:`CFLAGS` (:func:`build_id`) and of casadi's
    version; next to the library, a JSON file holds each function's :func:`function_meta`.
    Both are written whole (temporary file, then renamed), the JSON last, so an entry with its
    JSON is complete.

    Returns
    -------
    tuple
        The library and the metadata of its functions, in ``build()``'s order.

    Raises
    ------
    OSError, subprocess.CalledProcessError
        If there is no C compiler, or compiling fails.
    """
    import casadi as ca

    digest = hashlib.sha256(f"{name}|{key!r}|{ca.CasadiMeta.version()}|{build_id()}".encode())
    for path in (Path(__file__), *modules, *sources):
        digest.update(path.read_bytes())
    stem = f"{name}_{digest.hexdigest()[:20]}"
    folder = cache_folder()
    library, meta_file = folder / f"{stem}.so", folder / f"{stem}.json"
    if library.exists() and meta_file.exists():
        try:
            meta = json.loads(meta_file.read_text())
            if isinstance(meta, list) and all(isinstance(m, dict) for m in meta):
                return library, meta
        except (OSError, ValueError):
            pass  # unreadable: rebuilt below
    funs = build()
    meta = [function_meta(f) for f in funs]
    built = compile_library(funs, name, sources, stem=stem)
    with tempfile.NamedTemporaryFile("w", dir=folder, suffix=".tmp", delete=False) as f:
        json.dump(meta, f)
    os.chmod(f.name, 0o644)
    os.replace(f.name, meta_file)
    return built, meta


def build_id() -> str:
    """The compiler and the flags a library is built with, as they enter the cache keys.

    Returns
    -------
    str
        ``repr`` of the compiler (:func:`c_compiler`) and :data:`CFLAGS`.
    """
    return repr((c_compiler(), CFLAGS))


def compile_command(cc: str, c_file: str, sources: tuple[Path, ...], library: Path) -> list[str]:
    """The command that compiles ``c_file`` and ``sources`` into the shared library ``library``.

    Returns
    -------
    list of str
        ``cc``, :data:`CFLAGS`, ``-fPIC -shared``, the sources, ``-o library -lm``.
    """
    return [cc, *CFLAGS, "-fPIC", "-shared", c_file, *map(str, sources), "-o", str(library), "-lm"]


def _with_cse(fun: Any) -> Any:
    """``fun`` with common subexpressions eliminated (casadi's ``cse``), for the C code.

    The same operations on the same operands, each computed once: the outputs are bit-equal,
    and the NMPC's linearisation has 45 % fewer instructions and takes 40 % less time
    (``benchmarks/bench_nmpc_parts.py`` prints both).
    """
    import casadi as ca

    ins = fun.sx_in()
    return ca.Function(fun.name(), ins, fun.call(ins), fun.name_in(), fun.name_out(), {"cse": True})


def compile_library(
    funs: list[Any],
    name: str,
    sources: tuple[Path, ...] = (),
    *,
    stem: str | None = None,
    cse: bool = True,
) -> Path:
    """Generate ``funs`` to C, compile them with ``sources`` into one shared library (cached).

    The library is named ``stem``, else by ``name`` and a hash of the functions, of the
    sources' text and of :func:`build_id`, in :func:`cache_folder`; it is built with
    :func:`compile_command` in a temporary folder and moved there whole, so a concurrent
    process never loads a half-written file.

    Raises
    ------
    OSError, subprocess.CalledProcessError
        If there is no C compiler, or compiling fails.
    """
    import casadi as ca

    cc = c_compiler()
    if cc is None:
        raise OSError("no C compiler found")
    if cse:  # benchmarks/bench_nmpc_parts.py compares with and without
        funs = [_with_cse(f) if f.is_a("SXFunction") else f for f in funs]
    if stem is None:
        digest = hashlib.sha256(build_id().encode())
        for f in funs:
            digest.update(f.serialize().encode())
        for src in sources:
            digest.update(src.read_bytes())
        stem = f"{name}_{digest.hexdigest()[:20]}"
    folder = cache_folder()
    library = folder / f"{stem}.so"
    if library.exists():
        return library
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        gen = ca.CodeGenerator(f"{name}.c")
        for f in funs:
            gen.add(f)
        c_file = gen.generate(tmp + os.sep)
        tmp_lib = Path(tmp) / library.name
        subprocess.run(
            compile_command(cc, c_file, sources, tmp_lib), check=True, capture_output=True
        )
        os.replace(tmp_lib, library)
    return library


def cached_function(
    name: str, key: tuple[Any, ...], build: Callable[[], Any], *, modules: tuple[Path, ...] = ()
) -> CompiledFunction | InterpretedFunction:
    """``build()``'s casadi function compiled to C, found in the disk cache by ``key``.

    On a cache hit (:func:`cached_library`) the casadi graph is not built; without a C compiler,
    or if compiling fails, ``build()``'s interpreted function (logged once).
    """
    if c_compiler() is None:
        warn_once("no C compiler found: the NMPC and the plant run uncompiled (slower)")
        return InterpretedFunction(build())
    try:
        library, meta = cached_library(name, key, lambda: [build()], modules=modules)
        return CompiledFunction(meta[0], library)
    except (OSError, subprocess.CalledProcessError, ValueError) as e:
        warn_once("compiling %s failed (%s): interpreted casadi functions", name, e)
        return InterpretedFunction(build())
