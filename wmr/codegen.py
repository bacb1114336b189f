"""Generated C from the one robot model :func:`wmr.robot.eq34`: the machinery every generated
library uses (CasADi SX, ``casadi.CodeGenerator``, a C compiler, ctypes), and the plant's own
library, the Robot FMU's step.

A *spec* says what one library is specialised to; it has ``prefix()`` (the library's name and
the prefix of its symbols, a hash of the generating sources and of the spec, so that two builds
never clash in one process) and ``functions()`` (the CasADi Functions it holds).  Two specs:
:class:`PlantSpec` here, and the NMPC's :class:`controllers.nmpc_codegen.Spec`.

``PlantSpec(substeps)``: one function, ``step``, ``substeps`` RK4 steps of eq. 34 over a time
step that is an input, the torques held: what :func:`wmr.robot.step` computes (in the wheel
speeds; its float path in the body velocities, so the two agree to rounding, 1e-15 on a
0.05 s step; ``tests/test_codegen.py``), and the body velocity at the new state, the same floats
as :func:`wmr.robot.body_velocity` of it (so the Robot FMU's step is one call).

Where a library comes from: ``formation build`` (:mod:`fmus.build`) compiles it into its FMU's
resources and the FMU loads it from there; in-process :func:`cached_library` finds it in a cache
folder (:func:`cache_dir`), generating and compiling it there on first use.  Without CasADi or a
C compiler (:func:`find_compiler`: ``$CC``, ``cc``, ``gcc``, ``clang``, else the ``ziglang``
package's ``zig cc``) nothing is generated and the float/NumPy path runs (the loaders say why).
"""
from __future__ import annotations

import ctypes
import hashlib
import importlib.util
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import astuple, dataclass
from pathlib import Path

import numpy as np

from . import robot

NX, NU = robot.NX, robot.NU
#: compiler flags: -O1 (the NMPC's qp function of N = 10 ran 9.6 us against -O2's 8.8 us, and
#: compiled in 3 s against 8.5 s); no -march (an FMU's library must run on any machine of its
#: platform); no contraction into FMAs (the same rounding from every compiler)
CFLAGS = ("-O1", "-shared", "-fPIC", "-ffp-contract=off")
#: environment variable naming the cache folder of compiled libraries
CACHE_ENV = "FORMATION_CODEGEN_CACHE"
_SUFFIX = {"win32": ".dll", "darwin": ".dylib"}.get(sys.platform, ".so")
#: shapes of a one-robot step function's inputs and output: state, torques, the
#: :data:`wmr.robot.MODEL_PARAMETERS` followed by the time step [s]
STEP_IO = ({"x": (NX,), "u": (NU,), "par": (len(robot.MODEL_PARAMETERS) + 1,)}, {"x": (NX,)})
#: the plant's step (:class:`PlantSpec`): :data:`STEP_IO`, and the body velocity (v, omega) at the new state
PLANT_IO = (STEP_IO[0], {**STEP_IO[1], "vel": (2,)})


class CodegenUnavailable(RuntimeError):
    """The generated library cannot be had here (no CasADi, no compiler, a failed compile)."""


def source_digest(module_name: str, files) -> str:
    """SHA-256 of ``files`` as in the repository: a bundled copy's import prefix (what the
    module ``module_name`` is imported under before its repository name, e.g.
    ``formation_<Model>_<hash12>.`` in an FMU, fmus/bundle.py) removed."""
    base = module_name.split(".")
    bundle = ".".join(base[:-2]) + "." if len(base) > 2 else ""
    texts = (Path(f).read_bytes() for f in files)
    prefix = bundle.encode()
    return hashlib.sha256(b"".join(t.replace(prefix, b"") if prefix else t for t in texts)).hexdigest()


#: SHA-256 of this module and :mod:`wmr.robot`, read once at import: the key names the code that
#: runs, even if the files change later
SOURCE_DIGEST = source_digest(__name__, (__file__, robot.__file__))


def library_key(digest: str, spec) -> str:
    """Hex SHA-256 of a sources' ``digest``, the spec (its type and fields) and :data:`CFLAGS`."""
    h = hashlib.sha256(digest.encode())
    h.update(repr((type(spec).__name__, astuple(spec), CFLAGS)).encode())
    return h.hexdigest()


def library_name(spec) -> str:
    """File name of the library of ``spec``: ``<prefix>.so`` (.dll, .dylib)."""
    return f"{spec.prefix()}{_SUFFIX}"


# --------------------------------------------------------------------------- building blocks
def casadi_module():
    """CasADi, or :class:`CodegenUnavailable` without it."""
    try:
        import casadi
    except ImportError:
        raise CodegenUnavailable("CasADi is not installed (pip install casadi)") from None
    return casadi


def symbols(ca, shapes: dict) -> dict:
    """An SX symbol per input in CasADi's layout of the row-major NumPy array: the NumPy
    (..., c) array is the CasADi matrix (c, prod(...)) (column k = NumPy row k), so a NumPy
    matrix arrives transposed."""
    out = {}
    for name, shape in shapes.items():
        cols = shape[-1]
        rows = int(np.prod(shape[:-1])) if len(shape) > 1 else 1
        out[name] = ca.SX.sym(name, cols, rows) if len(shape) > 1 else ca.SX.sym(name, cols)
    return out


def dense_function(ca, name: str, ins: dict, outs: dict, in_shapes: dict, out_shapes: dict):
    """A CasADi Function with dense outputs ``outs`` given in the layout of :func:`symbols`
    (a matrix transposed), flattened."""
    res = [ca.reshape(ca.densify(outs[key]), -1, 1) for key in out_shapes]
    return ca.Function(name, [ins[k] for k in in_shapes], res, [f"i_{k}" for k in in_shapes],
                       [f"o_{k}" for k in out_shapes])


def rk4(ca, x, u, par, substeps: int):
    """``substeps`` RK4 steps of eq. 34 over ``par[-1]`` seconds (symbols; ``par`` the
    :data:`wmr.robot.MODEL_PARAMETERS` and the time step)."""
    k = [par[i] for i in range(len(robot.MODEL_PARAMETERS))]
    hs = par[len(robot.MODEL_PARAMETERS)] / substeps
    uu = ca.vertsplit(u)

    def f(z):
        return ca.vertcat(*robot.eq34(ca.vertsplit(z), uu, k, ca))

    for _ in range(substeps):
        k1 = f(x)
        k2 = f(x + 0.5 * hs * k1)
        k3 = f(x + 0.5 * hs * k2)
        k4 = f(x + hs * k3)
        x = x + (hs / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def step_function(ca, name: str, substeps: int):
    """The Function ``name`` of :data:`STEP_IO`: ``substeps`` RK4 steps of eq. 34 over ``par[-1]``."""
    ins, outs = STEP_IO
    s = symbols(ca, ins)
    return dense_function(ca, name, s, {"x": rk4(ca, s["x"], s["u"], s["par"], substeps)}, ins, outs)


def plant_function(ca, name: str, substeps: int):
    """The Function ``name`` of :data:`PLANT_IO`: :func:`step_function`'s new state and its body
    velocity (:func:`wmr.robot.wheel_body_velocity`, the same operations as
    :func:`wmr.robot.body_velocity` on the new state: the same floats)."""
    ins, outs = PLANT_IO
    s = symbols(ca, ins)
    x = rk4(ca, s["x"], s["u"], s["par"], substeps)
    k = robot.MODEL_PARAMETERS
    v, omega = robot.wheel_body_velocity(x[3], x[4], s["par"][k.index("wheel_radius")], s["par"][k.index("half_track")])
    return dense_function(ca, name, s, {"x": x, "vel": ca.vertcat(v, omega)}, ins, outs)


# --------------------------------------------------------------------------- compiling
def c_source(spec) -> str:
    """The C source of the library of ``spec`` (CasADi's code generator)."""
    ca = casadi_module()
    prefix = spec.prefix()
    gen = ca.CodeGenerator(f"{prefix}.c", {"with_header": False, "casadi_int": "long long int"})
    for fn in spec.functions():
        gen.add(fn)
    with tempfile.TemporaryDirectory(prefix="formation_codegen_") as tmp:
        gen.generate(tmp + os.sep)
        return (Path(tmp) / f"{prefix}.c").read_text()


def find_compiler() -> list[str] | None:
    """The C compiler command: ``$CC``, else the first of ``cc``, ``gcc``, ``clang`` on PATH,
    else ``python -m ziglang cc -mcpu=baseline`` when the ``ziglang`` package is installed
    (zig cc compiles for the build machine's own CPU unless told: its FMAs and vector
    instructions would not run everywhere); None if none."""
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        path = shutil.which(name) if name else None
        if path:
            return [path]
    if importlib.util.find_spec("ziglang") is not None:
        return [sys.executable, "-m", "ziglang", "cc", "-mcpu=baseline"]
    return None


def compile_library(spec, out_dir: Path) -> Path:
    """Generate and compile the library of ``spec`` into ``out_dir`` (atomically replaced).

    Raises
    ------
    CodegenUnavailable
        Without CasADi, without a compiler, or when the compiler fails (its last line).
    """
    compiler = find_compiler()
    if compiler is None:
        raise CodegenUnavailable("no C compiler found ($CC, cc, gcc, clang on PATH, or the ziglang "
                                 "package: pip install ziglang)")
    source = c_source(spec)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / library_name(spec)
    with tempfile.TemporaryDirectory(prefix="formation_codegen_", dir=out_dir) as tmp:
        src = Path(tmp) / f"{spec.prefix()}.c"
        src.write_text(source)
        partial = Path(tmp) / target.name
        cmd = [*compiler, *CFLAGS, str(src), "-o", str(partial), "-lm"]
        try:
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise CodegenUnavailable(f"{' '.join(compiler)}: {exc}") from None
        if done.returncode != 0 or not partial.is_file():
            last = (done.stderr.strip().splitlines() or ["(no output)"])[-1]
            raise CodegenUnavailable(f"{' '.join(compiler)} failed (status {done.returncode}): {last}")
        os.replace(partial, target)
    return target


def cache_dir() -> Path:
    """Folder of the in-process library cache: ``$FORMATION_CODEGEN_CACHE``, else
    ``formation-fmu-codegen`` in the temporary directory (libraries are named by their key)."""
    return Path(os.environ.get(CACHE_ENV) or Path(tempfile.gettempdir()) / "formation-fmu-codegen")


def cached_library(spec) -> Path:
    """The library of ``spec`` in :func:`cache_dir`, compiled there if missing
    (:class:`CodegenUnavailable` if it cannot be, also when the folder cannot be written)."""
    path = cache_dir() / library_name(spec)
    if path.is_file():
        return path
    try:
        return compile_library(spec, cache_dir())
    except OSError as exc:
        raise CodegenUnavailable(f"cache folder {cache_dir()}: {exc.strerror or exc}") from None


def find_library(spec, library_dir: Path | None) -> Path:
    """The library of ``spec`` in ``library_dir`` (e.g. an FMU's resources; never compiled
    there), or with None :func:`cached_library`; CodegenUnavailable when it cannot be had."""
    if library_dir is None:
        return cached_library(spec)
    path = Path(library_dir) / library_name(spec)
    if not path.is_file():
        raise CodegenUnavailable(f"no generated library {path.name} in {path.parent.name}/ (built without "
                                 "CasADi or a C compiler, or for another specialisation)")
    return path


# --------------------------------------------------------------------------- loading
class Call:
    """One generated function bound through ctypes, with preallocated buffers.

    ``arg[name]`` / ``res[name]`` are NumPy views (row-major shapes) of the buffers the C
    function reads and writes; an input can instead be bound to another function's buffer, an
    output to a buffer of the caller's (:meth:`bind`, :meth:`bind_output`).
    """

    def __init__(self, lib, name: str, ins: dict, outs: dict):
        fn = getattr(lib, name)
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int]
        work = getattr(lib, f"{name}_work")
        work.restype = ctypes.c_int
        sizes = [ctypes.c_longlong() for _ in range(4)]
        if work(*[ctypes.byref(v) for v in sizes]) != 0:
            raise CodegenUnavailable(f"{name}: work size query failed")
        n_arg, n_res, n_iw, n_w = (v.value for v in sizes)
        self.arg = {k: np.zeros(shape) for k, shape in ins.items()}
        self.res = {k: np.zeros(shape) for k, shape in outs.items()}
        self._iw = np.zeros(max(n_iw, 1), dtype=np.int64)
        self._w = np.zeros(max(n_w, 1))
        self._argp = (ctypes.c_void_p * max(n_arg, len(ins)))(*[a.ctypes.data for a in self.arg.values()])
        self._resp = (ctypes.c_void_p * max(n_res, len(outs)))(*[a.ctypes.data for a in self.res.values()])
        self._names = list(ins)
        self._out_names = list(outs)
        self._fn = fn
        self._call = (ctypes.addressof(self._argp), ctypes.addressof(self._resp), self._iw.ctypes.data,
                      self._w.ctypes.data, 0)

    def bind(self, name: str, buffer: np.ndarray) -> None:
        """Read input ``name`` from ``buffer`` (C-contiguous float64 of its shape) instead."""
        _check_buffer(name, buffer, self.arg[name].shape)
        self.arg[name] = buffer
        self._argp[self._names.index(name)] = buffer.ctypes.data

    def bind_output(self, name: str, buffer: np.ndarray) -> None:
        """Write output ``name`` into ``buffer`` (C-contiguous float64 of its shape, e.g. a slice
        of an FMU's variable buffer; it must outlive the binding) instead."""
        _check_buffer(name, buffer, self.res[name].shape)
        self.res[name] = buffer
        self._resp[self._out_names.index(name)] = buffer.ctypes.data

    def __call__(self) -> None:
        if self._fn(*self._call) != 0:
            raise FloatingPointError("generated function failed")


def _check_buffer(name: str, buffer: np.ndarray, shape: tuple) -> None:
    if buffer.shape != shape or not buffer.flags.c_contiguous or buffer.dtype != np.float64:
        raise ValueError(f"{name}: expected a C-contiguous float64 buffer of shape {shape}")


def open_library(path: Path):
    """``ctypes.CDLL`` of ``path``; CodegenUnavailable when it cannot be loaded."""
    try:
        return ctypes.CDLL(str(path))
    except OSError as exc:
        raise CodegenUnavailable(f"{Path(path).name}: {exc}") from None


# --------------------------------------------------------------------------- the plant
@dataclass(frozen=True)
class PlantSpec:
    """The plant's library (the Robot FMU's step): ``substeps`` RK4 steps of eq. 34 over a
    time step that is an input, and the body velocity at the new state (:data:`PLANT_IO`)."""

    substeps: int  #: RK4 steps per call

    def prefix(self) -> str:
        return f"formation_plant_{library_key(SOURCE_DIGEST, self)[:16]}"

    def functions(self) -> list:
        return [plant_function(casadi_module(), f"{self.prefix()}_step", self.substeps)]


class GeneratedPlant:
    """The plant library's ``step`` (:class:`PlantSpec`) bound through ctypes: :meth:`step`, or
    :attr:`call` (:class:`Call`) with its buffers bound by the caller."""

    def __init__(self, path: Path, spec: PlantSpec):
        self.path, self.spec = Path(path), spec
        lib = open_library(self.path)
        try:
            self.call = Call(lib, f"{spec.prefix()}_step", *PLANT_IO)
        except AttributeError as exc:
            raise CodegenUnavailable(f"{self.path.name}: {exc}") from None
        self._lib = lib

    def step(self, x, u, parameters) -> np.ndarray:
        """The state after :attr:`PlantSpec.substeps` RK4 steps from ``x`` (5,) under ``u`` (2,)
        held; ``parameters`` the :data:`wmr.robot.MODEL_PARAMETERS` and the time step [s]."""
        call = self.call
        call.arg["x"][:] = x
        call.arg["u"][:] = u
        call.arg["par"][:] = parameters
        call()
        return call.res["x"].copy()


def load(bind, spec, library_dir: Path | None = None):
    """``bind(path, spec)`` of the library of ``spec`` (:func:`find_library`): ``(bound, "")``, or
    ``(None, reason)`` when it cannot be had (the caller's fallback path runs)."""
    try:
        return bind(find_library(spec, library_dir), spec), ""
    except CodegenUnavailable as exc:
        return None, str(exc)


def load_plant(spec: PlantSpec, library_dir: Path | None = None) -> tuple[GeneratedPlant | None, str]:
    """The plant's library of ``spec`` (:func:`load`); ``(None, reason)`` when the float path has
    to be used."""
    return load(GeneratedPlant, spec, library_dir)
