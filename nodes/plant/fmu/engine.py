"""An FMU (FMI 2.0 or 3.0 co-simulation) as the plant's engine, through fmpy.

:class:`FmuEngine` is an :class:`nodes.plant.engine.EngineModel`: the plant feeds it what the
engine sees of the actuators and reads its outputs, as it does the Python engine. The mapping
(:mod:`nodes.plant.fmu.mapping`) says which FMU variable is which plant quantity.

Opening the FMU (:func:`open_fmu`) checks everything that can be checked before a run, each
failure one :class:`~rig.errors.ConfigError` naming the configuration key: the file is a zip with
a model description, FMI 2.0 or 3.0, a co-simulation interface, a binary for this machine, every
mapped variable exists with the right causality, type (Real / Float64) and unit, the step size.

The step is the plant's hot path (1 kHz inside a 500 Hz node): the value references and the
ctypes buffers are prepared once, and each step is three calls into the FMU's own functions
(set inputs, doStep, get outputs), without fmpy's per-call wrappers or any per-step dict. A
``doStep`` (or get/set) that returns an error puts the engine into a failed state: the reason
(the function, the time, the FMU's own log message) is logged once and kept in :attr:`failure`,
the outputs hold their last values, and the FMU is not called again (the plant sets bit 0 of
PLANT_STATUS.FAULT_MASK). ``getFMUstate`` / ``setFMUstate`` are not used.
"""

from __future__ import annotations

import ctypes
import difflib
import logging
import math
import os
import shutil
import tempfile
import time
import weakref
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from nodes.plant.fmu.mapping import INPUT_UNITS, OUTPUT_UNITS, FmuVariable
from rig.errors import ConfigError

if TYPE_CHECKING:  # pragma: no cover
    from nodes.plant.params import EngineParams

log = logging.getLogger("nodes.plant")

_STATUS = ("ok", "warning", "discard", "error", "fatal", "pending")
_REAL = ("Real", "Float64")


@dataclass(frozen=True)
class FmuInfo:
    """What :func:`open_fmu` found: the model description and the checked mapping."""

    path: str
    shown: str
    fmi: int  #: 2 or 3
    md: Any  #: fmpy's ModelDescription
    inputs: tuple[tuple[int, float, float], ...]  #: per actuator: (value reference, scale, offset)
    outputs: dict[str, tuple[int, float, float]]  #: plant output -> (value reference, scale, offset)
    parameters: tuple[tuple[int, float], ...]  #: (value reference, value)
    x0: tuple[int, ...]  #: value references of the initial-state parameters (or none)
    substeps: int  #: FMU steps per plant step (fmu_step = "default_experiment"), else 1
    step_s: float  #: the FMU's communication step


class _Err:
    """One ``error:`` line naming the configuration file and key."""

    def __init__(self, file: str):
        self.file = file

    def __call__(self, key: str, msg: str) -> ConfigError:
        head = f"{self.file}: " if self.file else ""
        return ConfigError(f"{head}plant.engine.{key}: {msg}")


def _read_description(path: str, shown: str, err: _Err):
    import fmpy

    if not os.path.isfile(path):
        raise err("fmu", f'expected an existing FMU file, got "{shown}" (build the shipped one with `rig fmu build`)')
    if not zipfile.is_zipfile(path):
        raise err("fmu", f"{shown} is not an FMU: not a zip file")
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
    if "modelDescription.xml" not in names:
        raise err("fmu", f"{shown} is not an FMU: no modelDescription.xml in the zip")
    try:
        md = fmpy.read_model_description(path, validate=False)
    except Exception as exc:  # fmpy raises plain exceptions for a bad XML
        raise err("fmu", f"{shown}: cannot read its modelDescription.xml: {exc}") from None
    if md.fmiVersion not in ("2.0", "3.0"):
        raise err("fmu", f"{shown} is FMI {md.fmiVersion}: expected FMI 2.0 or 3.0")
    if md.coSimulation is None:
        kinds = [k for k, v in (("model exchange", md.modelExchange), ("scheduled execution",
                 getattr(md, "scheduledExecution", None))) if v is not None]
        raise err("fmu", f"{shown} has no co-simulation interface (it has {' and '.join(kinds) or 'none'})")
    fmi = int(md.fmiVersion[0])
    plat = fmpy.platform if fmi == 2 else fmpy.platform_tuple
    lib = f"binaries/{plat}/{md.coSimulation.modelIdentifier}{fmpy.sharedLibraryExtension}"
    if lib not in names:
        have = sorted({n.split("/")[1] for n in names if n.startswith("binaries/") and n.count("/") >= 2})
        srcs = " (and sources: compile them for this machine first)" if any(n.startswith("sources/") for n in names) else ""
        raise err("fmu", f"{shown} has no binary for this machine ({lib}); it has "
                  f"{', '.join(have) or 'no binaries'}{srcs}")
    return md, fmi


def _variable(md, table: str, key: str, m: FmuVariable, causality: tuple[str, ...], err: _Err):
    by_name = {v.name: v for v in md.modelVariables}
    v = by_name.get(m.variable)
    if v is None:
        close = difflib.get_close_matches(m.variable, list(by_name), n=1)
        hint = f' (did you mean "{close[0]}"?)' if close else ""
        raise err(f"{table}.{key}.variable", f'expected a variable of the FMU, got "{m.variable}"{hint}')
    where = f"{table}.{key}.variable"
    if v.causality not in causality:
        raise err(where, f'"{m.variable}" has causality {v.causality}, expected {" or ".join(causality)}')
    if v.type not in _REAL:
        raise err(where, f'"{m.variable}" is of type {v.type}, expected Real (FMI 2) or Float64 (FMI 3)')
    unit = v.unit or (v.declaredType.unit if getattr(v, "declaredType", None) is not None else None)
    if m.unit and unit != m.unit:
        raise err(f"{table}.{key}.unit", f'"{m.variable}" is in {unit or "no unit"!s}, the mapping says "{m.unit}"')
    if v.causality == "parameter" and v.variability not in ("fixed", "tunable"):
        raise err(where, f'"{m.variable}" has variability {v.variability}, expected fixed or tunable')
    return v


def _step_size(eng: EngineParams, md, plant_step_s: float, err: _Err) -> tuple[int, float]:
    cs = md.coSimulation
    de = md.defaultExperiment
    de_step = float(de.stepSize) if de is not None and de.stepSize is not None else None
    if eng.fmu_step == "plant":
        if not cs.canHandleVariableCommunicationStepSize and de_step is not None and not math.isclose(
                de_step, plant_step_s, rel_tol=1e-9):
            raise err("fmu_step", f"the FMU steps only at {de_step:g} s (canHandleVariableCommunicationStepSize "
                      f'false), the plant at {plant_step_s:g} s: use fmu_step = "default_experiment"')
        return 1, plant_step_s
    if de_step is None or not de_step > 0:
        raise err("fmu_step", '"default_experiment", but the FMU has no DefaultExperiment stepSize')
    n = plant_step_s / de_step
    if abs(n - round(n)) > 1e-6 or round(n) < 1:
        raise err("fmu_step", f"the FMU's step {de_step:g} s does not divide the plant's {plant_step_s:g} s")
    return int(round(n)), plant_step_s / round(n)


def open_fmu(eng: EngineParams, plant_step_s: float) -> FmuInfo:
    """Read and check the FMU of ``[plant.engine]`` against its mapping; raises ConfigError."""
    err = _Err(eng.config_file)
    try:
        import fmpy  # noqa: F401
    except ImportError:
        raise err("model", '"fmu" needs fmpy: pip install -e \'.[fmi]\'') from None
    path = eng.fmu_path or os.path.abspath(eng.fmu)
    md, fmi = _read_description(path, eng.fmu, err)
    inputs = []
    for a in INPUT_UNITS:
        m = eng.fmu_inputs[a]
        v = _variable(md, "fmu_inputs", a, m, ("input",), err)
        inputs.append((v.valueReference, m.scale, m.offset))
    outputs = {}
    for k in OUTPUT_UNITS:
        if k in eng.fmu_outputs:
            m = eng.fmu_outputs[k]
            v = _variable(md, "fmu_outputs", k, m, ("output",), err)
            outputs[k] = (v.valueReference, m.scale, m.offset)
    params = []
    for name, value in eng.fmu_parameters.items():
        v = _variable(md, "fmu_parameters", name, FmuVariable(name), ("parameter",), err)
        params.append((v.valueReference, float(value)))
    x0 = tuple(_variable(md, "fmu_x0", str(i), FmuVariable(n), ("parameter",), err).valueReference
               for i, n in enumerate(eng.fmu_x0))
    n, h = _step_size(eng, md, plant_step_s, err)
    return FmuInfo(path, eng.fmu, fmi, md, tuple(inputs), outputs, tuple(params), x0, n, h)


class _Messages:
    """The FMU's log: the last message above "ok" is kept for the failure's reason."""

    def __init__(self):
        self.last = ""

    def __call__(self, status: int, message: bytes | None) -> None:
        text = message.decode("utf-8", "replace") if message else ""
        if status > 0:
            self.last = text
        log.log(logging.INFO if status == 0 else logging.WARNING, "FMU [%s] %s", _label(status), text)


def _label(status: int) -> str:
    return _STATUS[status] if 0 <= status < len(_STATUS) else f"status {status}"


class _Instance:
    """One instance of the FMU, its lifecycle through fmpy, and its three hot functions."""

    def __init__(self, info: FmuInfo, messages: _Messages):
        self.info = info
        self.dir = tempfile.mkdtemp(prefix="rig-fmu-")
        cwd = os.getcwd()
        try:
            self.slave = self._instantiate(info, messages)
        except BaseException:
            shutil.rmtree(self.dir, ignore_errors=True)
            raise
        finally:
            os.chdir(cwd)  # fmpy changes into the binaries' folder, and stays there when loading fails
        #: set when a call failed: FMI allows only freeInstance (and reset) after an error
        self.failed = [False]
        self._finalizer = weakref.finalize(self, _cleanup, self.slave, self.dir, self.failed)
        #: The instance pointer, as the raw functions take it.
        self.component = ctypes.c_void_p(self.slave.component)

    def _instantiate(self, info: FmuInfo, messages: _Messages):
        import fmpy

        md = info.md
        fmpy.extract(info.path, unzipdir=self.dir)
        ident = md.coSimulation.modelIdentifier
        if info.fmi == 2:
            from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                                   fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)
            from fmpy.logging import addLoggerProxy

            slave = FMU2Slave(guid=md.guid, unzipDirectory=self.dir, modelIdentifier=ident, instanceName="plant_engine")
            cb = fmi2CallbackFunctions()
            cb.logger = fmi2CallbackLoggerTYPE(lambda env, name, status, cat, msg: messages(status, msg))
            cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(fmpy.calloc)
            cb.freeMemory = fmi2CallbackFreeMemoryTYPE(fmpy.free)
            addLoggerProxy(ctypes.byref(cb))
            slave.instantiate(callbacks=cb)
            lib = ctypes.PyDLL(self._library(info))  # the library fmpy loaded (dlopen gives its handle again)
            self.set, self.get, self.do = (_raw(lib, f"fmi2{n}") for n in ("SetReal", "GetReal", "DoStep"))
            self.flag_refs = (ctypes.c_int(1),)  # noSetFMUStatePriorToCurrentCommunicationPoint
        else:
            from fmpy.fmi3 import FMU3Slave

            slave = FMU3Slave(guid=md.instantiationToken, unzipDirectory=self.dir, modelIdentifier=ident,
                              instanceName="plant_engine")
            slave.instantiate(logMessage=lambda env, status, cat, msg: messages(status, msg))
            lib = ctypes.PyDLL(self._library(info))
            self.set, self.get, self.do = (_raw(lib, f"fmi3{n}") for n in ("SetFloat64", "GetFloat64", "DoStep"))
            #: noSetFMUStatePriorToCurrentPoint, then eventHandlingNeeded, terminateSimulation,
            #: earlyReturn, lastSuccessfulTime (outputs)
            self.flags = (ctypes.c_bool(), ctypes.c_bool(), ctypes.c_bool(), ctypes.c_double())
            self.flag_refs = (ctypes.c_bool(True), *(ctypes.byref(f) for f in self.flags))
        return slave

    def _library(self, info: FmuInfo) -> str:
        import fmpy

        plat = fmpy.platform if info.fmi == 2 else fmpy.platform_tuple
        ident = info.md.coSimulation.modelIdentifier
        return os.path.join(self.dir, "binaries", plat, ident + fmpy.sharedLibraryExtension)

    def initialise(self, params: Sequence[tuple[int, float]], vrs: list[int], values: list[float]) -> None:
        """Set parameters, enter and leave initialisation at t = 0 with the inputs at ``values``."""
        s = self.slave
        setter = s.setReal if self.info.fmi == 2 else s.setFloat64
        if params:
            setter([vr for vr, _ in params], [v for _, v in params])
        if self.info.fmi == 2:
            s.setupExperiment(startTime=0.0)
            s.enterInitializationMode()
        else:
            s.enterInitializationMode(startTime=0.0)
        setter(vrs, values)
        s.exitInitializationMode()

    def close(self) -> None:
        self._finalizer()


def _raw(lib: ctypes.PyDLL, name: str):
    """A ctypes function of the FMU's library without argument conversion (the hot path passes
    ctypes objects prepared once: half the cost per call of fmpy's typed functions), through
    ``PyDLL``: the call keeps the GIL, so that a step of a few microseconds never hands the
    interpreter to another thread of the node's process and waits for it to come back."""
    f = lib[name]
    f.restype = ctypes.c_int
    f.argtypes = None
    return f


def _cleanup(slave, folder: str, failed: list[bool]) -> None:
    for call in ((slave.freeInstance,) if failed[0] else (slave.terminate, slave.freeInstance)):
        try:
            call()
        except Exception:  # a failed FMU may refuse to terminate: free it anyway
            pass
    shutil.rmtree(folder, ignore_errors=True)


class FmuEngine:
    """An FMU as the plant's engine (see the module docstring).

    Parameters
    ----------
    p : EngineParams
        ``[plant.engine]`` with ``model = "fmu"``: the design point, the FMU and its mapping.
    plant_step_s : float
        The plant's model step (``1 / [plant].step_rate_hz``).
    """

    state_names = ("nh", "pi_t")
    input_names = ("wf", "a8", "a125")

    def __init__(self, p: EngineParams, plant_step_s: float = 0.001):
        self.params = p
        self.fmu = info = open_fmu(p, plant_step_s)
        self.messages = _Messages()
        f = p.unit_fraction
        d = [p.design(a) for a in INPUT_UNITS]
        #: per input: engineering = design + u * (f design); FMU value = scale * engineering + offset
        self._in_map = tuple((dd, f * dd, sc, off) for dd, (_, sc, off) in zip(d, info.inputs))
        n_in, out_keys = len(info.inputs), list(info.outputs)
        self._in_vr = (ctypes.c_uint32 * n_in)(*[vr for vr, _, _ in info.inputs])
        self._in = (ctypes.c_double * n_in)()
        self._out_vr = (ctypes.c_uint32 * len(out_keys))(*[info.outputs[k][0] for k in out_keys])
        self._out = (ctypes.c_double * len(out_keys))()
        self._n_in_c, self._n_out_c = ctypes.c_size_t(n_in), ctypes.c_size_t(len(out_keys))
        self._out_map = tuple((k, info.outputs[k][1], info.outputs[k][2]) for k in out_keys)
        self._out_keys = tuple(out_keys)
        #: every mapped output has scale 1 and offset 0 (the values are taken as they are)
        self._identity = all(sc == 1.0 and off == 0.0 for _, sc, off in self._out_map)
        self._complete = set(out_keys) >= {"p_in_kpa", "p_out_kpa", "t_gas_k"}
        self._h = info.step_s
        self._h_c = ctypes.c_double(info.step_s)
        self.instance: _Instance | None = None
        #: Why the FMU stopped (None while it runs): the call, the time and the FMU's message.
        self.failure: str | None = None
        #: The plant time (s from the first step) at which it failed.
        self.failed_at_s: float | None = None
        self.do_step_calls = 0
        self.do_step_ns = 0
        self.do_step_max_ns = 0
        self.reset()

    @classmethod
    def from_params(cls, p: EngineParams, plant_step_s: float = 0.001) -> FmuEngine:
        return cls(p, plant_step_s)

    # ----------------------------------------------------------------- lifecycle
    def reset(self, x0: Sequence[float] | None = None) -> None:
        """Back to t = 0 at the design point (or the normalised state ``x0``, through ``fmu_x0``)."""
        info = self.fmu
        if x0 is not None and not info.x0:
            raise ConfigError('plant.engine.fmu_x0: expected the names of the 2 FMU parameters that take the '
                              "initial state (reset with a state other than the design point)")
        params = list(info.parameters)
        if x0 is not None:
            params += [(info.x0[0], float(x0[0])), (info.x0[1], float(x0[1]))]
        if self.instance is not None:
            self.instance.close()
        err = _Err(self.params.config_file)
        self.failure = self.failed_at_s = None
        self.messages.last = ""
        try:
            self.instance = _Instance(info, self.messages)
            self._u = (0.0, 0.0, 0.0)
            self._load_inputs(self._u)
            self.instance.initialise(params, list(self._in_vr), list(self._in))
        except ConfigError:
            raise
        except Exception as exc:  # fmpy raises plain exceptions for a library or call that fails
            why = f" ({self.messages.last})" if self.messages.last else ""
            raise err("fmu", f"{info.shown}: cannot start the FMU: {exc}{why}") from None
        self._k = 0
        self._t = 0.0
        inst, n_in, n_out = self.instance, self._n_in_c, self._n_out_c
        c = inst.component
        fmi3 = info.fmi == 3
        self._set_args = (c, self._in_vr, n_in, self._in) + ((n_in,) if fmi3 else ())
        self._get_args = (c, self._out_vr, n_out, self._out) + ((n_out,) if fmi3 else ())
        self._do_tail = (self._h_c, *inst.flag_refs)
        #: FMI 3's terminateSimulation flag (None for FMI 2)
        self._terminate = inst.flags[1] if fmi3 else None
        st = self._get_outputs()
        if st > 1:
            raise err("fmu", f"{info.shown}: reading its outputs after initialisation returned {_label(st)}"
                      f"{': ' + self.messages.last if self.messages.last else ''}")
        self._y = self._engineering()

    def close(self) -> None:
        """Free the FMU instance and its extracted files (also done at exit)."""
        if self.instance is not None:
            self.instance.close()
            self.instance = None

    # ----------------------------------------------------------------- the step
    def _load_inputs(self, u_norm: Sequence[float]) -> None:
        buf = self._in
        for i, (d, k, sc, off) in enumerate(self._in_map):
            buf[i] = sc * (d + u_norm[i] * k) + off

    def step(self, dt: float, u_norm: Sequence[float]) -> np.ndarray:
        """Advance by ``dt`` (the plant's step) with ``u_norm`` held; the new normalised state."""
        if self.failure is None:
            u = self._u = (float(u_norm[0]), float(u_norm[1]), float(u_norm[2]))
            buf = self._in
            for i, (d, k, sc, off) in enumerate(self._in_map):
                buf[i] = sc * (d + u[i] * k) + off
            t0 = time.perf_counter_ns()
            why = self._advance()
            ns = time.perf_counter_ns() - t0
            self.do_step_calls += 1
            self.do_step_ns += ns
            if ns > self.do_step_max_ns:
                self.do_step_max_ns = ns
            if why is None:
                self._y = self._engineering()
        return self.x

    def _advance(self) -> str | None:
        """Set the inputs, run the FMU steps of one plant step, read the outputs; a failure's reason."""
        inst = self.instance
        st = inst.set(*self._set_args)
        if st > 1:
            return self._fail("set inputs", st)
        do, c, tail, h, k = inst.do, inst.component, self._do_tail, self._h, self._k
        for _ in range(self.fmu.substeps):
            st = do(c, ctypes.c_double(k * h), *tail)
            if st > 1:
                return self._fail("doStep", st)
            if self._terminate is not None and self._terminate.value:
                return self._fail("doStep (terminateSimulation)", 3)
            k += 1
            self._k = k
        self._t = k * h
        st = inst.get(*self._get_args)
        if st > 1:
            return self._fail("get outputs", st)
        return None

    def _get_outputs(self) -> int:
        return self.instance.get(*self._get_args)

    def _fail(self, what: str, status: int) -> str:
        msg = self.messages.last
        self.instance.failed[0] = True
        self.failed_at_s = self._k * self._h
        self.failure = (f"FMU {self.fmu.shown}: {what} at t = {self._k * self._h:.6g} s (FMU time) returned "
                        f"{_label(status)}{': ' + msg if msg else ''}; the engine holds its last outputs")
        log.error("plant engine failed: %s", self.failure)
        return self.failure

    # ----------------------------------------------------------------- outputs
    def _engineering(self) -> dict[str, float]:
        vals = self._out[:]
        if self._identity:
            y = dict(zip(self._out_keys, vals))
        else:
            y = {k: sc * v + off for (k, sc, off), v in zip(self._out_map, vals)}
        if self._complete:
            return y
        p = self.params
        if "p_out_kpa" not in y:
            y["p_out_kpa"] = p.p_out_design_kpa
        if "p_in_kpa" not in y:
            y["p_in_kpa"] = y["pi_t"] * y["p_out_kpa"]
        if "t_gas_k" not in y:
            x0, x1 = self._state(y)
            u, dx, du = self._u, p.t_gas_dx, p.t_gas_du
            dtg = dx[0] * x0 + dx[1] * x1 + du[0] * u[0] + du[1] * u[1] + du[2] * u[2]
            y["t_gas_k"] = p.t_gas_design_k * (1.0 + p.unit_fraction * dtg)
        return y

    def _state(self, y: dict[str, float]) -> tuple[float, float]:
        p = self.params
        f = p.unit_fraction
        return (y["nh_pct"] / p.nh_design_pct - 1.0) / f, (y["pi_t"] / p.pi_t_design - 1.0) / f

    @property
    def x(self) -> np.ndarray:
        """Normalised state ``[dn_h, dpi_t]``, from the outputs n_h and pi_t."""
        return np.array(self._state(self._y))

    def outputs(self) -> dict[str, float]:
        """Engineering outputs (:data:`nodes.plant.engine.OUTPUTS`), held since a failure."""
        return dict(self._y)

    def info(self) -> dict[str, Any]:
        """The FMU, its state, and the cost of its steps (for the plant's status)."""
        n = self.do_step_calls
        md = self.fmu.md
        return {
            "model": "fmu", "fmu": self.fmu.path, "fmi_version": md.fmiVersion, "model_name": md.modelName,
            "step_s": self._h, "substeps": self.fmu.substeps, "t_s": self._t, "failure": self.failure,
            "step_calls": n, "step_us_mean": (self.do_step_ns / n / 1e3) if n else None,
            "step_us_max": self.do_step_max_ns / 1e3 if n else None,
        }
