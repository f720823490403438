"""A compiled per-sample kernel (kernel.c) for the numerical cores, loaded with ctypes.

Why it is here (README "The compiled per-sample kernel", docs/performance.md, fourth and sixth
rounds): after three rounds of trimming numpy calls, the plant's contact-free step, the
observer's two folded products with the clip and power of (8) and the allocator were still a
few dozen numpy calls each, and each numpy call costs 0.5-1 us whatever its size: call
overhead, not arithmetic; the controller's update, the sensor transform with its fault check
and the vibration and coil monitors were a few dozen lines of float arithmetic each, at a
fraction of a us per line. One C call per stage (about 1 us through ctypes, one address
passed) does the same operations. The numpy/Python code of each core stays: it is the
reference, and the fallback.

Which is used, decided per core instance when it is built (`library`):

- ``AMB_KERNEL=numpy``: the numpy code;
- ``AMB_KERNEL=c``: the C kernel, an error (`KernelUnavailable`) if it cannot be built;
- unset or ``auto``: the C kernel if a C compiler builds it, else the numpy code.

The kernel is compiled at first use (not at install: an editable install, a wheel and the
scripts all get it the same way, and a changed kernel.c is picked up at once) with ``$CC``
(default ``gcc``) into ``$XDG_CACHE_HOME/amb_kernel`` (default ``~/.cache/amb_kernel``), one
file per hash of the source, the compiler's version line and the flags. It is written to a
temporary file in that folder and renamed into place (atomic on one file system), so node
processes that start together each compile at most once and never load a half-written file.
`status` says which is used and why; the nodes log it once at start.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import ClassVar

import numpy as np

__all__ = ["KernelUnavailable", "Library", "bind", "column_major", "library", "pointer",
           "status"]

SOURCE = Path(__file__).with_name("kernel.c")
#: -ffp-contract=off: no fused multiply-add, so the order written in kernel.c is the order
#: computed; -O3 vectorises the column loops without reordering any sum.
FLAGS = ("-O3", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math", "-std=c99")
CHOICES = ("auto", "c", "numpy")


class KernelUnavailable(RuntimeError):
    """AMB_KERNEL=c, but the kernel could not be built or loaded (the message says why)."""


class _Observer(ctypes.Structure):
    _fields_ = [(name, ctypes.c_void_p) for name in
                ("m1t", "m2t", "x", "h1", "h2", "gap_min", "gap_max", "ft", "r_ext", "out_min",
                 "out_max", "extra")] + [
               (name, ctypes.c_long) for name in ("size", "rows1", "rows2", "n_g", "i_g", "n",
                                                  "n_o", "i_o", "rows_f")]


class _Allocator(ctypes.Structure):
    _fields_ = [(name, ctypes.c_void_p) for name in
                ("mt", "abt", "u", "h", "ab", "disc", "out", "saturated", "gap_lo", "gap_hi",
                 "limit")] + [(name, ctypes.c_long) for name in ("n", "cols")]


class _PlantFree(ctypes.Structure):
    _fields_ = [(name, ctypes.c_void_p) for name in
                ("kt", "pt", "qt", "u", "v", "x_next", "gap_limit")] + [
               (name, ctypes.c_long) for name in ("n", "nz", "size")]


class _PlantTry(ctypes.Structure):
    _fields_ = [(name, ctypes.c_void_p) for name in
                ("kt", "kgt", "krt", "pzt", "prt", "pft", "qrt", "qxt", "gap_limit", "hg", "hrg",
                 "z", "f", "active", "x_new", "pen0", "rate0", "pen", "force", "work")] + [
               (name, ctypes.c_double) for name in ("kc", "cc", "tau")] + [
               (name, ctypes.c_long) for name in ("n", "nz")]


class _Controller(ctypes.Structure):
    _fields_ = [(name, ctypes.c_void_p) for name in
                ("obs", "y", "cmd", "inputs", "c", "vgt", "dkbt", "q_hat", "v_hat", "f_s",
                 "d_hat", "qf", "z", "z_used", "means", "out", "e", "s", "saturated")] + [
               (name, ctypes.c_double) for name in ("t_s", "mean_keep", "mean_new")] + [
               (name, ctypes.c_long) for name in ("n_u", "law", "ff", "bias")] + [
               (name, ctypes.c_void_p) for name in ("lrt", "lvt", "tsig", "wp")] + [
               ("lag", ctypes.c_long)]


class _Sensors(ctypes.Structure):
    _fields_ = [(name, ctypes.c_void_p) for name in
                ("x", "jt", "w", "range", "healthy", "redundant", "prev", "same", "energy",
                 "q_prev", "dq", "q")] + [
               (name, ctypes.c_double) for name in
               ("residual", "mean", "above", "since_residual", "stuck_residual", "threshold",
                "drift_threshold", "a_drift", "a_burst", "burst_ratio", "stuck_samples",
                "persist_samples", "alpha", "dt")] + [
               (name, ctypes.c_long) for name in ("detect", "parity", "inconsistent",
                                                  "have_prev", "have_q_prev", "filtered")]


class _Vibration(ctypes.Structure):
    _fields_ = [(name, ctypes.c_void_p) for name in
                ("x", "ring", "sums", "peak_index", "peak_value", "head", "len")] + [
               ("count", ctypes.c_double), ("n", ctypes.c_long), ("w", ctypes.c_long)]


class _Coil(ctypes.Structure):
    _fields_ = [(name, ctypes.c_void_p) for name in
                ("step", "xu", "x_next", "history", "rows", "i_meas", "threshold",
                 "residuals", "magnitude", "best")] + [
               (name, ctypes.c_long) for name in ("m", "n_delays", "head", "exact")]


class _CoilLimit(ctypes.Structure):
    _fields_ = [(name, ctypes.c_void_p) for name in
                ("jt", "near", "d_op", "at", "d_lo", "d_hi", "limit", "a", "h0", "k1", "k2",
                 "pattern", "u", "q", "f_pair", "d")] + [
               ("min_gap", ctypes.c_double), ("n", ctypes.c_long)]


class Library:
    """The loaded kernel: ``bind(name, **fields)`` gives a call of one function on one struct."""

    #: kernel function -> (its struct, its return type)
    STRUCTS: ClassVar[dict] = {"amb_observer_estimate": (_Observer, None),
               "amb_allocator_currents": (_Allocator, ctypes.c_int),
               "amb_plant_free_step": (_PlantFree, ctypes.c_int),
               "amb_plant_try_block": (_PlantTry, ctypes.c_int),
               "amb_controller_update": (_Controller, ctypes.c_int),
               "amb_sensors_update": (_Sensors, ctypes.c_int),
               "amb_vibration_push": (_Vibration, ctypes.c_int),
               "amb_coil_residual": (_Coil, ctypes.c_int),
               "amb_coil_saturated": (_CoilLimit, ctypes.c_int)}

    def __init__(self, path: Path) -> None:
        self.path = path
        # PyDLL: the calls keep the GIL (about 1 us each); CDLL would release and take it back
        # on every call, and another Python thread of the process could take it in between
        self._dll = ctypes.PyDLL(str(path))
        self._functions = {}
        for name, (struct, restype) in self.STRUCTS.items():
            fn = getattr(self._dll, name)
            fn.argtypes = [ctypes.c_void_p]
            fn.restype = restype
            self._functions[name] = fn

    def bind(self, name: str, **fields):
        """``call()`` of kernel function `name` on a struct of `fields`: an array field takes
        the array's address (`pointer`, checked; a view for an offset into a buffer), a field
        given another ``bind`` call the address of that call's struct (a kernel function that
        runs another: `amb_controller_update` the observer's step), the others their value.
        The call holds the arrays and calls, so they live as long as it does."""
        struct_type, _ = self.STRUCTS[name]
        held = [value for value in fields.values()
                if isinstance(value, (np.ndarray, functools.partial))]
        struct = struct_type(**{key: pointer(value) if isinstance(value, np.ndarray)
                                else ctypes.addressof(value.keep[0])
                                if isinstance(value, functools.partial) else value
                                for key, value in fields.items()})
        call = functools.partial(self._functions[name], ctypes.addressof(struct))
        call.keep = (struct, tuple(held))
        return call


def pointer(array: np.ndarray) -> int:
    """Address of a C-contiguous float64 (or bool) array's data, checked."""
    if not array.flags.c_contiguous or array.dtype not in (np.float64, np.bool_):
        raise ValueError(f"amb_kernel.pointer: expected a C-contiguous float64 or bool array, "
                         f"got {array.dtype} with flags {array.flags}")
    return array.ctypes.data


def column_major(matrix) -> np.ndarray:
    """A matrix's column-major copy as the kernel reads it (a C-contiguous array of M^T)."""
    return np.ascontiguousarray(np.asarray(matrix, dtype=float).T)


def bind(name: str, **fields):
    """`Library.bind` on the process's kernel (only after `library` returned it)."""
    return _load().bind(name, **fields)


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "amb_kernel"


def _compile() -> Path:
    """Path of the compiled kernel in the cache, compiling it if it is not there."""
    cc = os.environ.get("CC", "gcc")
    compiler = shutil.which(cc)
    if compiler is None:
        raise KernelUnavailable(f"no C compiler found ({cc!r} is not on PATH)")
    try:
        version = subprocess.run([compiler, "--version"], capture_output=True, text=True,
                                 timeout=30, check=True).stdout.splitlines()[0]
    except (OSError, subprocess.SubprocessError, IndexError) as err:
        raise KernelUnavailable(f"{compiler} --version failed: {err}") from err
    source = SOURCE.read_bytes()
    key = hashlib.sha256(source + version.encode() + " ".join(FLAGS).encode()).hexdigest()[:20]
    folder = _cache_dir()
    target = folder / f"kernel-{key}.so"
    if target.exists():
        return target
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".kernel-{key}-", suffix=".so", dir=folder)
        os.close(fd)
    except OSError as err:
        raise KernelUnavailable(f"cannot write to the kernel cache {folder}: {err}") from err
    try:
        proc = subprocess.run([compiler, *FLAGS, "-o", tmp, str(SOURCE), "-lm"],
                              capture_output=True, text=True, timeout=120, check=False)
        if proc.returncode != 0:
            raise KernelUnavailable(f"{compiler} failed on {SOURCE}: {proc.stderr.strip()}")
        os.replace(tmp, target)         # atomic: a loader sees no file or the whole file
    except (OSError, subprocess.SubprocessError) as err:
        raise KernelUnavailable(f"compiling {SOURCE} failed: {err}") from err
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return target


@functools.lru_cache(maxsize=1)
def _load_or_reason():
    try:
        return _build_library(), ""
    except KernelUnavailable as err:
        return None, str(err)


def _build_library() -> Library:
    path = _compile()
    try:
        return Library(path)
    except OSError as err:
        raise KernelUnavailable(f"cannot load {path}: {err}") from err


def _load() -> Library:
    lib, reason = _load_or_reason()
    if lib is None:
        raise KernelUnavailable(reason)
    return lib


def _choice() -> str:
    choice = os.environ.get("AMB_KERNEL", "auto").strip().lower() or "auto"
    if choice not in CHOICES:
        raise ValueError(f"AMB_KERNEL: expected one of {CHOICES}, got {choice!r}")
    return choice


def library() -> Library | None:
    """The C kernel for a core being built now, or None for its numpy code (module notes)."""
    choice = _choice()
    if choice == "numpy":
        return None
    lib, reason = _load_or_reason()
    if lib is None and choice == "c":
        raise KernelUnavailable(f"AMB_KERNEL=c: {reason}")
    return lib


def status() -> str:
    """One line: which per-sample code the cores built now use, and why."""
    choice = _choice()
    if choice == "numpy":
        return "per-sample kernel: numpy (AMB_KERNEL=numpy)"
    lib, reason = _load_or_reason()
    if lib is None:
        return f"per-sample kernel: numpy ({reason})"
    return f"per-sample kernel: C ({lib.path.name}; AMB_KERNEL=numpy for the numpy code)"
