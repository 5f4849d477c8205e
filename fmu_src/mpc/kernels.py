"""Optional compiled kernels of the controller's per-sample arithmetic.

``fmu_src/mpc/native/mpc_kernels.c`` computes the SDC matrices (:meth:`fmu_src.mpc.sdc.SdcModel.A`),
the position-attitude Jacobian (:func:`fmu_src.mpc.sdc.position_attitude_jacobian`), the
zero-order hold (:class:`fmu_src.mpc.discretize.BatchZoh`) and the keep-out rows
(:func:`fmu_src.mpc.avoidance.keepout_rows`) for a batch of nodes. The numpy functions stay
the definitions and the fallback; the C versions give the same numbers (to rounding,
``tests/test_kernels.py``) without numpy's per-call overhead, which is most of a sample's
time at the controller's sizes.

The library is plain C (no Python or numpy headers) loaded with :mod:`ctypes`, so one
build serves every interpreter of a platform. Where it comes from:

- the controller FMU: ``binaries/<platform>/uavmpc_kernels.<ext>``, compiled by
  ``build_fmu.py`` (:func:`fmu_library`); an FMU never compiles at run time;
- library use (:func:`default`): compiled once per source version and compiler into
  the user cache (``$XDG_CACHE_HOME/uavmpc`` or ``~/.cache/uavmpc``) with the system C
  compiler (``$CC``, cc, gcc or clang);
- ``UAVMPC_KERNELS=off`` turns them off (numpy only); ``UAVMPC_KERNELS=/path/lib.so``
  uses that library.

Without a compiler, or when loading fails, everything runs on numpy, which is slower but
computes the same; :func:`default_status` says which is in use and why.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shlex
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

#: Must equal ``KERNELS_ABI`` in the C source.
ABI = 1
#: The C source.
SOURCE = Path(__file__).resolve().parent / "native" / "mpc_kernels.c"
#: Environment variable: ``off`` (numpy only) or the path of a library to use.
ENV_VAR = "UAVMPC_KERNELS"
#: Values of ENV_VAR that mean numpy only.
_OFF = ("off", "0", "no", "false", "numpy")
#: Base name of the library inside an FMU's ``binaries/<platform>/`` folder.
FMU_BASENAME = "uavmpc_kernels"
#: Compiler flags: optimised, but for the baseline of the architecture (an FMU travels).
CFLAGS = ("-O3", "-std=c99", "-shared", "-fPIC", "-fvisibility=hidden")
#: Seconds the compiler may take.
COMPILE_TIMEOUT = 120.0

_P = ctypes.c_void_p
_I = ctypes.c_int
_D = ctypes.c_double
# Largest sizes the C ZOH buffers hold (ZOH_MAX_N, ZOH_MAX_M).
_ZOH_MAX_N = _ZOH_MAX_M = 16


class KernelError(RuntimeError):
    """The kernels could not be compiled or loaded; the message says why."""


def shared_library_suffix() -> str:
    """``.so``, ``.dylib`` or ``.dll`` for this platform."""
    if sys.platform == "darwin":
        return ".dylib"
    return ".dll" if sys.platform.startswith("win") else ".so"


def fmi_platform() -> str | None:
    """The FMI 2.0 ``binaries`` folder name of this machine (``linux64``, ...), None if unknown."""
    bits64 = sys.maxsize > 2**32
    if sys.platform.startswith("linux"):
        return "linux64" if bits64 else "linux32"
    if sys.platform == "darwin":
        return "darwin64"
    if sys.platform.startswith("win"):
        return "win64" if bits64 else "win32"
    return None


def find_c_compiler() -> list[str] | None:
    """The C compiler command: ``$CC`` if set and found, else the first of cc, gcc, clang on PATH."""
    env_cc = shlex.split(os.environ.get("CC", ""))
    if env_cc and shutil.which(env_cc[0]):
        return [shutil.which(env_cc[0]) or env_cc[0], *env_cc[1:]]
    for name in ("cc", "gcc", "clang"):
        found = shutil.which(name)
        if found:
            return [found]
    return None


def compile_library(out: Path, cc: list[str] | None = None) -> list[str]:
    """Compile the kernels into the shared library ``out``; returns the command used.

    The library is written next to ``out`` and moved into place, so concurrent builds
    (pool workers) never load a half-written file.

    Raises
    ------
    KernelError
        No compiler, a Windows build (not supported: numpy is used there), or the
        compiler failed (the message holds the command and its last lines).
    """
    if sys.platform.startswith("win"):
        raise KernelError("compiling the kernels is not supported on Windows; numpy is used")
    cc = cc or find_c_compiler()
    if cc is None:
        raise KernelError("no C compiler found (set CC, or install cc, gcc or clang)")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=out.name + ".", suffix=".tmp", dir=out.parent)
    os.close(fd)
    cmd = [*cc, *CFLAGS, "-o", tmp, str(SOURCE), "-lm"]
    try:
        try:
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=COMPILE_TIMEOUT)
        except (OSError, subprocess.TimeoutExpired) as e:
            raise KernelError(f"running the C compiler failed: {shlex.join(cmd)}: {e}") from None
        if r.returncode != 0:
            tail = "\n".join((r.stderr or r.stdout).strip().splitlines()[-15:])
            raise KernelError(f"compiling {SOURCE.name} failed (exit {r.returncode}): {shlex.join(cmd)}\n{tail}")
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return cmd


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "uavmpc"


def cached_library_path(cc: list[str]) -> Path:
    """Where :func:`default` keeps the library built from this source with ``cc``."""
    key = hashlib.sha256()
    for part in (SOURCE.read_bytes(), shlex.join(cc).encode(), " ".join(CFLAGS).encode(), platform.machine().encode()):
        key.update(part)
        key.update(b"\0")
    return _cache_dir() / f"mpc_kernels-{key.hexdigest()[:16]}{shared_library_suffix()}"


def _contig(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=float)


def _ptr(a: np.ndarray) -> int:
    """Address of a C-contiguous array's data; the array must outlive the call."""
    # A ctypes view of the buffer takes a third of the time of ``a.ctypes.data`` (about 1 us
    # against 3 us, a dozen times per sample); read-only or empty arrays take the slow path.
    try:
        return ctypes.addressof(ctypes.c_char.from_buffer(a))
    except (TypeError, ValueError):  # read-only, or empty
        return a.ctypes.data


class Kernels:
    """The loaded library, with numpy-shaped wrappers.

    Parameters
    ----------
    path : pathlib.Path
        The shared library.

    Raises
    ------
    KernelError
        It cannot be loaded or was built from another version of the source (ABI).
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        try:
            lib = ctypes.CDLL(str(self.path))
            abi = lib.uavmpc_kernels_abi()
        except (OSError, AttributeError) as e:
            raise KernelError(f"cannot load the kernels {self.path}: {e}") from None
        if abi != ABI:
            raise KernelError(f"{self.path} has kernel ABI {abi}, this fmu_src needs {ABI}; rebuild it")
        lib.uavmpc_sdc_a.argtypes = [_I, _P, _P, _I, _P]
        lib.uavmpc_sdc_a.restype = None
        lib.uavmpc_position_attitude_jacobian.argtypes = [_I, _P, _P]
        lib.uavmpc_position_attitude_jacobian.restype = None
        lib.uavmpc_zoh.argtypes = [_I, _I, _I, _P, _P, _I, _P, _P, _P, _P, _P]
        lib.uavmpc_zoh.restype = _I
        lib.uavmpc_keepout_rows.argtypes = [_I, _I, _P, _P, _P, _P, _P, _D, _D, _D, _P, _P]
        lib.uavmpc_keepout_rows.restype = None
        self._lib = lib

    def __repr__(self) -> str:
        return f"Kernels({str(self.path)!r})"

    def sdc_a(self, x: np.ndarray, par: np.ndarray, drag: bool) -> np.ndarray:
        """``A_c(x)`` of :meth:`fmu_src.mpc.sdc.SdcModel.A`.

        Parameters
        ----------
        x : numpy.ndarray, shape (K, 12)
        par : numpy.ndarray, shape (9,)
            ``[mass (kg), g (m/s^2), rho (kg/m^3), CdA_x, CdA_y, CdA_z (m^2), J_xx, J_yy, J_zz (kg m^2)]``.
        drag : bool

        Returns
        -------
        numpy.ndarray, shape (K, 12, 12)
        """
        x, par = _contig(x), _contig(par)
        A = np.empty((x.shape[0], 12, 12))
        self._lib.uavmpc_sdc_a(x.shape[0], _ptr(x), _ptr(par), int(drag), _ptr(A))
        return A

    def position_attitude_jacobian(self, x: np.ndarray) -> np.ndarray:
        """:func:`fmu_src.mpc.sdc.position_attitude_jacobian`: states (K, 12) -> (K, 3, 3), m/s per rad."""
        x = _contig(x)
        J = np.empty((x.shape[0], 3, 3))
        self._lib.uavmpc_position_attitude_jacobian(x.shape[0], _ptr(x), _ptr(J))
        return J

    def zoh(
        self, A: np.ndarray, B: np.ndarray, dt: np.ndarray, x_scale: np.ndarray, u_scale: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """:class:`fmu_src.mpc.discretize.BatchZoh`: ``A`` (K, n, n), ``B`` (K, n, m) or (n, m), ``dt`` (K,) s.

        ``x_scale`` (n,) and ``u_scale`` (m,) are its similarity scaling. Returns ``Ad`` (K, n, n)
        and ``Bd`` (K, n, m).
        """
        A, B, dt = _contig(A), _contig(B), _contig(dt)
        x_scale, u_scale = _contig(x_scale), _contig(u_scale)
        K, n, m = A.shape[0], A.shape[1], B.shape[-1]
        if n > _ZOH_MAX_N or m > _ZOH_MAX_M:
            raise ValueError(f"the compiled ZOH takes at most {_ZOH_MAX_N} states and {_ZOH_MAX_M} inputs")
        Ad, Bd = np.empty((K, n, n)), np.empty((K, n, m))
        self._lib.uavmpc_zoh(
            K,
            n,
            m,
            _ptr(A),
            _ptr(B),
            int(B.ndim == 2),
            _ptr(dt),
            _ptr(x_scale),
            _ptr(u_scale),
            _ptr(Ad),
            _ptr(Bd),
        )
        return Ad, Bd

    def keepout_rows(
        self,
        p_lin: np.ndarray,
        track_n: np.ndarray,
        cylinder: np.ndarray,
        radius: np.ndarray,
        o_pred: np.ndarray,
        clearance: float,
        clearance_v: float,
        band: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        """:func:`fmu_src.mpc.avoidance.keepout_rows` on plain arrays: normals (N, K, 3) and lower (N, K), m."""
        p_lin, track_n, radius, o_pred = _contig(p_lin), _contig(track_n), _contig(radius), _contig(o_pred)
        cyl = np.ascontiguousarray(cylinder, dtype=np.intc)
        N, K = o_pred.shape[0], o_pred.shape[1]
        normals, lower = np.empty((N, K, 3)), np.empty((N, K))
        self._lib.uavmpc_keepout_rows(
            N,
            K,
            _ptr(p_lin),
            _ptr(track_n),
            _ptr(cyl),
            _ptr(radius),
            _ptr(o_pred),
            float(clearance),
            float(clearance_v),
            float(band),
            _ptr(normals),
            _ptr(lower),
        )
        return normals, lower


def fmu_library(binaries_dir: Path) -> Path:
    """Path of the kernels inside an FMU's ``binaries/<platform>/`` folder."""
    return Path(binaries_dir) / (FMU_BASENAME + shared_library_suffix())


def from_fmu(resources_dir: str | os.PathLike | None) -> tuple[Kernels | None, str]:
    """The kernels an FMU ships for this platform, next to its ``resources`` folder.

    Never raises (it runs inside the FMU): returns ``(None, reason)`` when there are
    none, they do not load, or ``UAVMPC_KERNELS=off``.
    """
    env = os.environ.get(ENV_VAR, "").strip()
    if env.lower() in _OFF:
        return None, f"{ENV_VAR}={env}: numpy only"
    plat = fmi_platform()
    if resources_dir is None or plat is None:
        return None, "no resources folder or unknown platform"
    path = fmu_library(Path(resources_dir).parent / "binaries" / plat)
    if env:
        path = Path(env)
    if not path.is_file():
        return None, f"the FMU has no {path.parent.name}/{path.name} (built without a C compiler?)"
    try:
        return Kernels(path), f"compiled kernels {path}"
    except KernelError as e:
        return None, str(e)


@functools.lru_cache(maxsize=1)
def _default() -> tuple[Kernels | None, str]:
    env = os.environ.get(ENV_VAR, "").strip()
    if env.lower() in _OFF:
        return None, f"{ENV_VAR}={env}: numpy only"
    try:
        if env:
            return Kernels(Path(env)), f"compiled kernels {env} ({ENV_VAR})"
        cc = find_c_compiler()
        if cc is None:
            return None, "numpy: no C compiler found (set CC, or install cc, gcc or clang)"
        path = cached_library_path(cc)
        if not path.is_file():
            try:
                compile_library(path, cc)
            except OSError:  # the cache is not writable (read-only home, sandbox): a private temp folder
                path = Path(tempfile.gettempdir()) / f"uavmpc-{os.getuid()}" / path.name
                if not path.is_file():
                    compile_library(path, cc)
        return Kernels(path), f"compiled kernels {path}"
    except (KernelError, OSError) as e:
        return None, f"numpy: {e}"


def default() -> Kernels | None:
    """The kernels for library use (compiled into the user cache on first use), None for numpy.

    Never raises; :func:`default_status` says why it is None.
    """
    return _default()[0]


def default_status() -> str:
    """What :func:`default` uses and why, one line."""
    return _default()[1]
