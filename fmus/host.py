"""What an FMU of this component set does for its host, whatever the host has installed.

Standard library and pythonfmu only, in syntax that Python 3.6 still parses: an FMU's
entry script (written by :mod:`fmus.build`) imports this module before anything else, so
that a host whose Python is too old, or lacks numpy, daqp ..., is told so in one line
instead of "Failed to instantiate model" or a crash.

- :func:`configure` (entry script): the FMU's name and the Python packages it imports;
  :func:`require` imports them all, or raises :class:`MissingPackages` naming the absent ones;
- :func:`unavailable_slave`: the stand-in slave class the entry script binds when the
  FMU's code cannot be imported; :class:`GuardedMeta` (metaclass of
  :class:`fmus.base.FormationSlave`) gives it when the slave's ``__init__`` fails at
  ``fmi2Instantiate``.  The stand-in writes the reason once to stderr (per FMU build and
  process) and to the host's FMI logger (per instance, also with ``loggingOn`` off: pythonfmu
  0.7.0 would drop it), returns fmi2OK and NaN / 0 / False / "" from every call, and
  fmi2Fatal from every ``fmi2DoStep``;
- :func:`guard_exit`: makes pythonfmu 0.7.0's library finalise its Python state before the
  C++ exit handlers destroy it (else ``free(): corrupted unsorted chunks`` at process exit);
- :func:`host_sentence`, :func:`read_requirements`: what the host needs, as the model
  description and ``documentation/index.html`` say it.

pythonfmu 0.7.0's C side (PySlaveInstance.cpp, fmi2.cpp) passes ``instance_name``,
``resources``, ``visible`` and ``logger`` (the address of its ``Fmi2Logger``) to the slave
class; only it passes ``logger``: the builder, which instantiates the class to write the
model description, gets the exception instead of a stand-in, so a broken build fails.
"""
import _ctypes
import abc
import ctypes
import importlib
import os
import struct
import sys

#: the oldest Python the FMUs' code runs on (checked with 3.10, 3.11, 3.12 and 3.13: README)
PYTHON_FLOOR = (3, 10)
#: the FMU's list of what it imports, under its ``resources/``
REQUIREMENTS_FILE = "requirements.txt"
#: its documentation page, in the FMU archive
DOCUMENTATION_FILE = "documentation/index.html"
FMI2_ERROR = 3
#: pythonfmu 0.7.0 (linux64, libstdc++): the layout of its ``Fmi2Logger`` object: bool
#: debugLogging_ (+8), std::string instanceName_ (+16 char* data, +24 size_t length),
#: std::vector categories_ (+48), ``const fmi2CallbackFunctions*`` (+72), whose first field
#: is the host's logger function and fifth (+32) its componentEnvironment
_NAME_DATA, _NAME_LENGTH, _CALLBACKS, _ENVIRONMENT = 16, 24, 72, 32
_LOGGER = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p,
                           ctypes.c_char_p)

_fmu = {"model": None, "modules": {}, "told": False}


def configure(model, modules):
    """Record the FMU's model name and its Python packages (module -> distribution)."""
    _fmu["model"] = model
    _fmu["modules"] = dict(modules)


class MissingPackages(ImportError):
    """Some of the Python packages an FMU imports are not importable in the host."""

    def __init__(self, modules):
        ImportError.__init__(self, "missing: " + ", ".join(modules), name=modules[0])
        self.modules = list(modules)


def require():
    """Import every package of :func:`configure`; MissingPackages naming all absent ones.

    An FMU imports some of them only when needed (DAQP finishes a stalled OSQP solve):
    importing them all now reports an absent one at instantiation, not in the middle of a run.
    """
    missing = []
    for module in sorted(_fmu["modules"]):
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if (exc.name or "").split(".")[0] != module:
                raise
            missing.append(module)
    if missing:
        raise MissingPackages(missing)


def _python():
    return "the host's Python %s (%s)" % (sys.version.split()[0], sys.prefix)


def explain(model, exc, starting=False):
    """One line: why the FMU ``model`` cannot run in this host (``exc`` what was raised;
    ``starting``: raised by the slave's ``__init__`` rather than while importing its code)."""
    if sys.version_info[:2] < PYTHON_FLOOR:
        return "%s.fmu needs Python >= %d.%d; the host runs Python %s (%s)" % (
            model, PYTHON_FLOOR[0], PYTHON_FLOOR[1], sys.version.split()[0], sys.prefix)
    modules = _fmu["modules"]
    if isinstance(exc, MissingPackages):
        names = [modules.get(m, m) for m in exc.modules]
        quoted = ", ".join("'%s'" % n for n in names)
        return "%s.fmu needs the Python package%s %s (pip install %s), which %s lacks" % (
            model, "s" if len(names) > 1 else "", quoted, " ".join(names), _python())
    missing = (getattr(exc, "name", None) or "") if isinstance(exc, ImportError) else ""
    top = missing.split(".")[0]
    if top and not top.startswith("formation_"):
        hint = " (pip install %s)" % modules[top] if top in modules else ""
        return "%s.fmu needs the Python module '%s'%s, which %s lacks" % (model, top, hint, _python())
    text = str(exc).splitlines()[0] if str(exc) else ""
    return "%s.fmu could not %s in %s: %s: %s" % (
        model, "start" if starting else "load its Python code", _python(), type(exc).__name__, text)


def fmi_log(kwargs, status, message, category="logStatusError"):
    """Send ``message`` to the host's fmi2CallbackLogger directly; False if that is not possible.

    Only when the C object at ``kwargs['logger']`` holds this instance's name where
    pythonfmu 0.7.0 keeps it: else the layout is not the one assumed, and nothing more is read.
    """
    address, name = kwargs.get("logger"), kwargs.get("instance_name") or ""
    if not address or not sys.platform.startswith("linux"):
        return False
    encoded = name.encode("utf-8")
    if ctypes.c_size_t.from_address(address + _NAME_LENGTH).value != len(encoded):
        return False
    data = ctypes.c_void_p.from_address(address + _NAME_DATA).value
    if not data or ctypes.string_at(data, len(encoded)) != encoded:
        return False
    callbacks = ctypes.c_void_p.from_address(address + _CALLBACKS).value
    function = ctypes.c_void_p.from_address(callbacks).value if callbacks else None
    if not function:
        return False
    environment = ctypes.c_void_p.from_address(callbacks + _ENVIRONMENT).value
    text = message.replace("%", "%%").encode("utf-8")  # the message is a printf format
    _LOGGER(function)(environment, encoded, status, category.encode(), text)
    return True


def report(kwargs, message):
    """``message`` to stderr (once per FMU build and process) and to the FMI logger."""
    if not _fmu["told"]:
        _fmu["told"] = True
        try:
            sys.stderr.write(message + "\n")
            sys.stderr.flush()
        except Exception:  # noqa: BLE001 -- a host without a usable stderr
            pass
    try:
        fmi_log(kwargs, FMI2_ERROR, message)
    except Exception:  # noqa: BLE001 -- never fail the host over a message
        pass


def _keep_alive(*objects):
    """Give back the references pythonfmu 0.7.0 drops when a call raises: its
    ``handle_py_exception`` releases the class, the instance and the log queue once per
    failed call (and fmi2FreeInstance again)."""
    for obj in objects:
        ctypes.pythonapi.Py_IncRef(ctypes.py_object(obj))


def unavailable_slave(exc, model=None, starting=False):
    """A slave class named ``model`` (default: the configured one) that reports ``exc``
    (:func:`explain`) and refuses to step."""
    from pythonfmu import Fmi2Slave  # here, not at the top: this module must import in any Python, to say why not

    model = model or _fmu["model"] or "this"
    message = explain(model, exc, starting)

    class FmuUnavailable(RuntimeError):
        """The FMU's code cannot run in this host."""

    def accept(self, *args, **kwargs):
        return None

    def getter(default):
        def get(self, vrs):  # a host that ignores statuses records NaN, not stale zeros
            return [default] * len(vrs)
        return get

    def do_step(self, current_time, step_size):
        _keep_alive(self, type(self), self.log_queue)
        raise FmuUnavailable(message)  # fmi2Fatal (fmi2Discard would let fmpy record NaN silently)

    def __init__(self, **kwargs):
        Fmi2Slave.__init__(self, **kwargs)
        if "logger" not in kwargs:  # the builder, not a host: the build must fail
            raise RuntimeError(message)
        guard_exit(self.resources, model)
        report(kwargs, message)

    namespace = {
        "__init__": __init__, "__doc__": "Stand-in: " + message, "do_step": do_step,
        "setup_experiment": accept, "enter_initialization_mode": accept, "exit_initialization_mode": accept,
        "terminate": accept, "set_real": accept, "set_integer": accept, "set_boolean": accept,
        "set_string": accept, "get_real": getter(float("nan")), "get_integer": getter(0),
        "get_boolean": getter(False), "get_string": getter(""), "_get_fmu_state": accept,
        "_set_fmu_state": accept, "_fmu_state_to_bytes": staticmethod(lambda state: b""),
        "_fmu_state_from_bytes": staticmethod(lambda data: None), "unavailable": message,
    }
    return type(model, (Fmi2Slave,), namespace)


class GuardedMeta(abc.ABCMeta):
    """Metaclass of the FMU slave classes: an exception from ``__init__`` while pythonfmu's C
    side instantiates (``fmi2Instantiate``) gives the stand-in of :func:`unavailable_slave`
    instead of a NULL instance (on which ecos and libcosim crash); any other caller (the
    builder, tests) gets the exception."""

    def __call__(cls, *args, **kwargs):
        try:
            return super().__call__(*args, **kwargs)
        except Exception as exc:  # noqa: BLE001
            if "logger" not in kwargs:
                raise
            return unavailable_slave(exc, cls.__name__, starting=True)(*args, **kwargs)


# --------------------------------------------------------------------------- exit guard
def _elf_symbols(path, names):
    """Values (st_value) of the symbols ``names`` in the ``.symtab`` of the ELF64 file
    ``path`` (little-endian); {} when it has none (a stripped library)."""
    with open(path, "rb") as f:
        data = f.read()
    if data[:6] != b"\x7fELF\x02\x01":
        return {}
    shoff, = struct.unpack_from("<Q", data, 0x28)
    shentsize, shnum = struct.unpack_from("<HH", data, 0x3A)
    sections = [struct.unpack_from("<IIQQQQIIQQ", data, shoff + k * shentsize) for k in range(shnum)]
    wanted = set(n.encode() for n in names)
    found = {}
    for _name, kind, _flags, _addr, offset, size, link, _info, _align, entsize in sections:
        if kind != 2 or not entsize:  # SHT_SYMTAB
            continue
        strings = sections[link][4]
        for pos in range(offset, offset + size, entsize):
            st_name, = struct.unpack_from("<I", data, pos)
            end = data.index(b"\0", strings + st_name)
            symbol = data[strings + st_name:end]
            if symbol in wanted:
                found[symbol.decode()] = struct.unpack_from("<Q", data, pos + 8)[0]
    return found


_pinned = {}
_symbols = {}


def guard_exit(resources, model_identifier):
    """Register this FMU library's ``finalizePythonInterpreter`` as a C exit handler.

    Why: pythonfmu 0.7.0's static ``shared_ptr<PyState>`` is destroyed by a C++ exit
    handler registered when its library was loaded; the library's destructor function
    then resets it again, writing into the freed block (valgrind: "Invalid read ... in
    finalizePythonInterpreter").  A handler registered now runs before that one (exit
    handlers run last-in first-out) and resets it while it is valid; both later resets
    find it empty.  It is registered with the library's own ``__dso_handle`` (read from
    its symbol table), so that unloading the library (fmi2FreeInstance in fmpy) runs and
    removes it with the library's other handlers, which is harmless there: at unloading
    the destructor function already runs first.  A library without symbol table is pinned
    (RTLD_NODELETE) instead, so that the handler never points into unmapped memory.
    Linux only; once per instance (the handler is idempotent).  Returns the library's
    path, or None when nothing was registered (not loaded from there, e.g. at build time).
    """
    if resources is None or not sys.platform.startswith("linux"):
        return None
    path = os.path.normpath(os.path.join(resources, os.pardir, "binaries", "linux64", model_identifier + ".so"))
    if path in _pinned or not os.path.isfile(path):
        return None
    try:
        library = ctypes.CDLL(path, mode=os.RTLD_NOLOAD | os.RTLD_LAZY)
    except OSError:  # not loaded from there
        return None
    try:
        finalize = ctypes.cast(library.finalizePythonInterpreter, ctypes.c_void_p).value
        stat = os.stat(path)
        key = (stat.st_size, stat.st_mtime_ns, stat.st_ino)
        if _symbols.get(path, (None,))[0] != key:
            _symbols[path] = (key, _elf_symbols(path, ("finalizePythonInterpreter", "__dso_handle")))
        symbols = _symbols[path][1]
        dso = None
        if len(symbols) == 2:
            dso = finalize - symbols["finalizePythonInterpreter"] + symbols["__dso_handle"]
            if ctypes.c_void_p.from_address(dso).value != dso:  # __dso_handle points to itself
                dso = None
        if dso is None:  # pin: the handler must outlive any unloading
            _pinned[path] = ctypes.CDLL(path, mode=os.RTLD_NOLOAD | os.RTLD_NODELETE | os.RTLD_LAZY)
        libc = ctypes.CDLL(None)
        libc.__cxa_atexit.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
        libc.__cxa_atexit.restype = ctypes.c_int
        libc.__cxa_atexit(finalize, None, dso)
    finally:
        _ctypes.dlclose(library._handle)  # our reference only: the host's keeps it loaded
    return path


# --------------------------------------------------------------------------- what the host needs
def read_requirements(resources):
    """The requirement specifiers (``numpy>=1.26``) of ``resources/requirements.txt``; [] without one."""
    path = os.path.join(resources or ".", REQUIREMENTS_FILE)
    if not os.path.isfile(path):
        return []
    with open(path, encoding="utf-8") as f:
        lines = [line.split("#")[0].strip() for line in f]
    return [line for line in lines if line]


def host_sentence(specifiers):
    """The sentence of the model description that says what the host needs."""
    packages = ", with " + ", ".join(specifiers) if specifiers else ""
    return ("Host: a Python >= %d.%d interpreter loaded in the host process%s (%s, %s)." % (
        PYTHON_FLOOR[0], PYTHON_FLOOR[1], packages, "resources/" + REQUIREMENTS_FILE, DOCUMENTATION_FILE))
