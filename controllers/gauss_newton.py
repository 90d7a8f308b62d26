"""The inner loop's Gauss-Newton iterations in one compiled call (``gauss_newton.c``).

:meth:`controllers.nmpc.Nmpc._solve_gauss_newton` runs each iteration from Python: the
linearisation (a compiled casadi function), a DAQP solve, a line search of compiled
evaluations, and numpy in between. Each of these crossings costs a few microseconds, which
added up to more than the compiled numerics themselves (``benchmarks/bench_cosim.py``). Here
the same iterations, operation for operation, run in C: the casadi-generated code of the two
functions and ``gauss_newton.c`` compiled into one library, calling DAQP's C entry points in the
installed ``daqp`` extension. One call per truck and step.

The DAQP structures in ``gauss_newton.c`` are those of daqp 0.11: with another version, or if
one check solve does not reproduce ``daqp.solve`` (to 1e-9, :data:`CHECK_RTOL`),
:meth:`GaussNewtonKernel.load` returns None and the NMPC keeps its Python iterations (the same
numbers to rounding, slower).
"""

from __future__ import annotations

import ctypes
import logging
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("gauss_newton.c")
#: daqp releases whose C structures gauss_newton.c declares.
DAQP_VERSIONS = ("0.11.",)
#: gauss_newton.c's status codes, in order (InnerStatus values).
STATUS = ("optimal", "iteration-limit", "state-softened", "fallback")
#: Relative tolerance of the check solve against ``daqp.solve`` (absolute: 1e-12). Structures
#: declared wrong give another exit flag or an answer wrong in its leading digits; rounding
#: (another build of the wrapper or of DAQP) is no reason to leave the C path.
CHECK_RTOL = 1e-9

_double_p = ctypes.POINTER(ctypes.c_double)


def _daqp_entry_points() -> tuple[int, int] | None:
    """Addresses of ``daqp_quadprog`` and ``daqp_default_settings`` (None: not usable)."""
    try:
        release = version("daqp")
    except PackageNotFoundError:
        return None
    if not release.startswith(DAQP_VERSIONS):
        log.info("daqp %s: the NMPC iterates in Python (its C path knows daqp 0.11)", release)
        return None
    import daqp

    try:
        lib = ctypes.CDLL(daqp.__file__)
        quadprog = ctypes.cast(lib.daqp_quadprog, ctypes.c_void_p).value
        settings = ctypes.cast(lib.daqp_default_settings, ctypes.c_void_p).value
    except (OSError, AttributeError):
        return None
    if quadprog is None or settings is None:
        return None
    return quadprog, settings


class GaussNewtonKernel:
    """``gn_solve`` of ``gauss_newton.c`` with its buffers; shared by the trucks of one model.

    Calls are sequential (one truck at a time); :meth:`solve`'s outputs are read before the next.
    """

    def __init__(self, library: Path, dims: tuple[int, int, int, int], daqp: tuple[int, int]):
        lib = ctypes.CDLL(str(library))
        int_t = ctypes.c_longlong
        n_w, n_iw = int_t(), int_t()
        if lib.gn_work(ctypes.byref(n_w), ctypes.byref(n_iw)) != 0:
            raise OSError("gn_work failed")
        n_u, n_g, n_r, h = dims
        self.n_u, self.h = n_u, h
        self._dims = np.array([n_u, n_g, n_r, h, 1], dtype=np.intc)
        lib.gn_buffer_size.restype = ctypes.c_int
        n_buf = lib.gn_buffer_size(self._dims.ctypes.data_as(ctypes.POINTER(ctypes.c_int)))
        self._buf = np.zeros(n_buf)
        self._sense = np.zeros(n_u + n_g, dtype=np.intc)
        self._w = np.zeros(max(int(n_w.value), 1))
        self._iw = (int_t * max(int(n_iw.value), 1))()
        self.out = np.zeros(5)  # [cost, terminal value, excess, iterations, status]
        self.X = np.zeros(3 * h)  # xhat(1..h)
        self._U = np.zeros(n_u)
        self._x0, self._Z = np.zeros(3), np.zeros(3 * (h + 1))
        self._own = tuple(a.ctypes.data for a in (self._dims, self._x0, self._U, self._Z))
        buffers = (self.out, self.X, self._buf, self._sense, self._w)
        self._outs = (*(a.ctypes.data for a in buffers), ctypes.addressof(self._iw))
        self._fn = lib.gn_solve
        self._fn.restype = ctypes.c_int
        self._fn.argtypes = [ctypes.c_void_p, ctypes.c_double, *[ctypes.c_void_p] * 17]
        self._quadprog, self._settings = daqp
        self._lib = lib  # keeps it loaded

    @classmethod
    def load(cls, library: Path, dims: tuple[int, int, int, int]) -> GaussNewtonKernel | None:
        """The kernel in ``library`` (compiled with :data:`SOURCE`), checked against DAQP.

        None where it cannot serve: a daqp release whose structures it does not know, or one
        check solve that does not reproduce ``daqp.solve`` (its exit flag, and its solution to
        :data:`CHECK_RTOL`).
        """
        daqp = _daqp_entry_points()
        if daqp is None:
            return None
        kernel = cls(library, dims, daqp)
        if not kernel._reproduces_daqp():
            log.warning("the NMPC's C iterations do not reproduce daqp.solve: Python iterations")
            return None
        return kernel

    def _reproduces_daqp(self) -> bool:
        """Whether DAQP called through the declared structures gives ``daqp.solve``'s answer."""
        import daqp

        n = 3
        H = np.array([[4.0, 1.0, 0.0], [1.0, 3.0, 0.5], [0.0, 0.5, 2.0]])
        f = np.array([1.0, -2.0, 0.5])
        A = np.array([[1.0, 1.0, 1.0]])
        upper, lower = np.array([0.1, 1.0, 1.0, 0.2]), np.array([-1.0, -1.0, -1.0, -0.2])
        x_ref, _, flag_ref, _ = daqp.solve(H, f, A, upper, lower)
        x, lam = np.zeros(n), np.zeros(4)
        sense = np.zeros(4, dtype=np.intc)

        class Problem(ctypes.Structure):
            _fields_ = [("n", ctypes.c_int), ("m", ctypes.c_int), ("ms", ctypes.c_int),
                        ("H", _double_p), ("f", _double_p), ("A", _double_p),
                        ("bupper", _double_p), ("blower", _double_p),
                        ("sense", ctypes.POINTER(ctypes.c_int)), ("break_points", ctypes.c_void_p),
                        ("nh", ctypes.c_int), ("problem_type", ctypes.c_int)]  # fmt: skip

        class Result(ctypes.Structure):
            _fields_ = [("x", _double_p), ("lam", _double_p), ("fval", ctypes.c_double),
                        ("soft_slack", ctypes.c_double), ("exitflag", ctypes.c_int),
                        ("iter", ctypes.c_int), ("nodes", ctypes.c_int),
                        ("solve_time", ctypes.c_double),
                        ("setup_time", ctypes.c_double)]  # fmt: skip

        settings = (ctypes.c_char * 512)()  # larger than daqp 0.11's DAQPSettings (152 bytes)
        ctypes.CFUNCTYPE(None, ctypes.c_void_p)(self._settings)(ctypes.addressof(settings))
        dp = lambda a: a.ctypes.data_as(_double_p)  # noqa: E731
        qp = Problem(n, 4, 3, dp(H), dp(f), dp(A), dp(upper), dp(lower),
                     sense.ctypes.data_as(ctypes.POINTER(ctypes.c_int)), None, 0, 0)  # fmt: skip
        res = Result(dp(x), dp(lam), 0.0, 0.0, 0, 0, 0, 0.0, 0.0)
        ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p)(self._quadprog)(
            ctypes.addressof(res), ctypes.addressof(qp), ctypes.addressof(settings)
        )
        close = np.allclose(x, x_ref, rtol=CHECK_RTOL, atol=1e-12)
        return res.exitflag == flag_ref and bool(close)

    def solve(
        self,
        x0: FloatArray,
        U: FloatArray,
        Z: FloatArray,
        bounds: tuple[int, int, int, int],
        max_iterations: int,
        tolerance: float,
        veh: FloatArray,
        lim: FloatArray | None,
    ) -> FloatArray | None:
        """The Gauss-Newton iterations from the guess ``U``; the solution (a new array).

        ``bounds`` are the addresses of four float64 arrays that outlive the call: the bounds
        ``lo``, ``hi`` of ``[U; G(U)]`` and ``xs_lo``, ``xs_hi`` of (8) on ``xhat(1..h)``.
        ``self.out`` then holds ``[cost r^T r, terminal value, excess over (8), iterations,
        status]`` (status: index into :data:`STATUS`) and ``self.X`` the predicted states
        ``xhat(1..h)`` of the solution. Returns None when a compiled function failed.
        With ``lim`` (``[F_min, F_max, F_rate, delta_rate, 1 if u_prev else 0, *u_prev]``: the
        envelope's limits at this step) and ``veh`` (``[F_x_min, F_x_max, delta_f_min,
        delta_f_max, m, tau2, scale of delta_f]``), the C code first sets the input and rate
        bounds in ``lo``, ``hi`` (as ``Nmpc._limits`` does); without, they are used as given.
        """
        self._dims[4] = max_iterations
        self._x0[:] = x0
        self._U[:] = U
        self._Z[:] = Z
        dims, x0_p, U_p, Z_p = self._own
        rc = self._fn(dims, tolerance, x0_p, U_p, Z_p, *bounds, *self._outs,
                      self._quadprog, self._settings, veh.ctypes.data,
                      None if lim is None else lim.ctypes.data)  # fmt: skip
        return None if rc != 0 else self._U.copy()
