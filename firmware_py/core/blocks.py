"""Layouts of the compiled core's fixed-size blocks (the shape of Embedded Coder's rtP / rtDW /
rtY).

One controller owns, allocated once in `FormationController.__init__`:

* ``F`` float64: parameters and float states (the fixed slots below, then the N-sized and
  table-sized parts whose offsets sit in ``I``);
* ``I`` int64: integer parameters, flags, counters and times (integer µs);
* the ESN's ``EF`` (float64: its parameters and states, then Ŵ3, z = [ℑ; b], the drive
  W1 ℑ + W2 b and the CSR values) and ``EI`` (int32: n, nnz, the CSR row pointers and columns),
  laid out in esn.py;
* ``ControlOutput.O`` float64: the outputs of one tick (O_* below), owned by the caller.

`formation_step(F, I, EF, EI, O, time_usec, own, nbr, nbr_valid, adjacency_row)` (formation.py)
reads and writes only these. The Python objects (Backstepping, CommandMapper, PathParameter,
DisturbanceObserver, CriticESN, ControlOutput) are views: their attributes are properties over
slots of the same blocks, so a parameter set between ticks (`ctrl.bs.k1 = …`) is what the next
compiled step reads. A standalone object (a unit test's `Backstepping(section)`) owns blocks of
the same layout.

Slot names are the owner's prefix and the quantity; 3-vectors and longer take consecutive slots.
"""
from __future__ import annotations

import numpy as np

from firmware_py.base.constants import CONTROLLER_KINDS


def _layout(names_sizes):
    out, k = {}, 0
    for name, size in names_sizes:
        out[name] = k
        k += size
    return out, k


# ---------------------------------------------------------------- F (float64)
_F, F_FIXED = _layout([
    # backstepping (9), (13)
    ("BS_K1", 1), ("BS_K2", 1), ("BS_K3", 1), ("BS_GUARD2", 1), ("BS_EPS", 1),
    # commands and limits
    ("CMD_PHI_MAX", 1), ("CMD_GAMMA_MAX", 1), ("CMD_MU_MAX", 1), ("CMD_KAPPA", 1),
    # path parameter θ, ϕ = θ̇, µ; TH_DOT_CORR: an additive θ̇ correction input (0 today)
    ("TH_THETA0", 1), ("TH_THETA_DOT0", 1), ("TH_THETA_DOT_MAX", 1),
    ("TH_THETA", 1), ("TH_PHI", 1), ("TH_MU", 1), ("TH_DOT_CORR", 1),
    # disturbance observer
    ("DOB_GAIN", 1), ("DOB_ZETA", 3), ("DOB_DHAT", 3), ("DOB_RATE", 3),
    # formation law
    ("FM_FILTER_W", 1), ("FM_THETA_SCALE", 1), ("FM_FF_FILT", 3), ("FM_FF_PREV", 3),
    ("FM_FID_STAR", 3), ("FM_I", 6), ("FM_GS", 9), ("FM_PUB", 12), ("FM_RAMP_S", 1),
    ("FM_PP", 6),
    # path-parameter coordination (coordination.py): its gain k_θ and saturation fraction,
    # the damping τ_d, the target's lag τ_c and their state (5 floats: coordination.py,
    # path_sync_s)
    ("SYNC_GAIN", 1), ("SYNC_FRAC", 1), ("SYNC_DAMP_S", 1), ("SYNC_LAG_S", 1), ("SYNC_STATE", 5),
    # the rejoin ramp (formation.py, rejoin_ramp_s): its duration T, its start and the error it
    # starts from
    ("RJ_RAMP_S", 1), ("RJ_T0_S", 1), ("RJ_E0", 3),
    # (13)'s cross-coupling term: the most gain it may put on f̃, in k3 (backstepping.py)
    ("BS_CROSS_K3", 1),
    # the rejoin's gate and the ramp's top speed (formation.py, rejoin_gate_m and
    # rejoin_ramp_speed_m_s), and this rejoin's ramp duration (RJ_RAMP_S or longer)
    ("RJ_GATE_M", 1), ("RJ_SPEED_M_S", 1), ("RJ_T_S", 1),
    # the rejoin ramp's start: 1 = from the vehicle's own velocity error (rejoin_ramp_start =
    # velocity), 0 = from rest; the velocity error it starts from and how long it takes
    # to bring it to 0
    ("RJ_FROM_VELOCITY", 1), ("RJ_V0", 3), ("RJ_TV_S", 1),
])
BS_K1 = _F["BS_K1"]
BS_K2 = _F["BS_K2"]
BS_K3 = _F["BS_K3"]
BS_GUARD2 = _F["BS_GUARD2"]
BS_EPS = _F["BS_EPS"]
CMD_PHI_MAX = _F["CMD_PHI_MAX"]
CMD_GAMMA_MAX = _F["CMD_GAMMA_MAX"]
CMD_MU_MAX = _F["CMD_MU_MAX"]
CMD_KAPPA = _F["CMD_KAPPA"]
TH_THETA0 = _F["TH_THETA0"]
TH_THETA_DOT0 = _F["TH_THETA_DOT0"]
TH_THETA_DOT_MAX = _F["TH_THETA_DOT_MAX"]
TH_THETA = _F["TH_THETA"]
TH_PHI = _F["TH_PHI"]
TH_MU = _F["TH_MU"]
TH_DOT_CORR = _F["TH_DOT_CORR"]
DOB_GAIN = _F["DOB_GAIN"]
DOB_ZETA = _F["DOB_ZETA"]
DOB_DHAT = _F["DOB_DHAT"]
DOB_RATE = _F["DOB_RATE"]
FM_FILTER_W = _F["FM_FILTER_W"]
FM_THETA_SCALE = _F["FM_THETA_SCALE"]
FM_FF_FILT = _F["FM_FF_FILT"]
FM_FF_PREV = _F["FM_FF_PREV"]
FM_FID_STAR = _F["FM_FID_STAR"]
FM_I = _F["FM_I"]
FM_GS = _F["FM_GS"]
FM_PUB = _F["FM_PUB"]
FM_RAMP_S = _F["FM_RAMP_S"]
FM_PP = _F["FM_PP"]
SYNC_GAIN = _F["SYNC_GAIN"]
SYNC_FRAC = _F["SYNC_FRAC"]
SYNC_DAMP_S = _F["SYNC_DAMP_S"]
SYNC_LAG_S = _F["SYNC_LAG_S"]
SYNC_STATE = _F["SYNC_STATE"]
RJ_RAMP_S = _F["RJ_RAMP_S"]
RJ_T0_S = _F["RJ_T0_S"]
RJ_E0 = _F["RJ_E0"]
BS_CROSS_K3 = _F["BS_CROSS_K3"]
RJ_GATE_M = _F["RJ_GATE_M"]
RJ_SPEED_M_S = _F["RJ_SPEED_M_S"]
RJ_T_S = _F["RJ_T_S"]
RJ_FROM_VELOCITY = _F["RJ_FROM_VELOCITY"]
RJ_V0 = _F["RJ_V0"]
RJ_TV_S = _F["RJ_TV_S"]

# ---------------------------------------------------------------- I (int64)
_I, I_SIZE = _layout([
    ("I_INDEX", 1), ("I_N", 1), ("I_KIND", 1), ("I_PATH_KIND", 1),
    ("I_HAS_LAST", 1), ("I_LAST_T", 1), ("I_TICKS", 1),
    ("I_REJ_INPUTS", 1), ("I_REJ_NBRS", 1),
    ("I_DIVERGED", 1), ("I_DIV_AT", 1), ("I_DIV_WHAT", 1),
    ("I_FF_STARTED", 1), ("I_DOB_STARTED", 1),
    ("I_SAT_PHI", 1), ("I_SAT_GAMMA", 1), ("I_SAT_MU", 1), ("I_GUARD_ACTIVE", 1),
    ("I_TH_CLIPPED", 1), ("I_REJOINED_AT", 1),
    # offsets into F of the sized parts
    ("I_OFF_ALOCAL", 1), ("I_OFF_BASE", 1), ("I_N_CHANGES", 1), ("I_OFF_CHT", 1),
    ("I_OFF_DELTA", 1),
    # coordination on (controller.path_sync = consensus), on this tick (neighbour θ given),
    # neighbour θ_j rejected (non-finite), and a rejoin requested for the next tick
    ("I_SYNC_ON", 1), ("I_SYNC_ACTIVE", 1), ("I_SYNC_REJ", 1), ("I_REJOIN_PENDING", 1),
    # a rejoin ramp under way
    ("I_RJ_ACTIVE", 1),
    # ticks where (13)'s cross-coupling gain was capped (backstepping.py)
    ("I_CROSS_CAPPED", 1),
    # back from a rejoin but not yet in its slot: its neighbour state is not the formation's
    ("I_RJ_JOINING", 1),
])
I_INDEX = _I["I_INDEX"]
I_N = _I["I_N"]
I_KIND = _I["I_KIND"]
I_PATH_KIND = _I["I_PATH_KIND"]
I_HAS_LAST = _I["I_HAS_LAST"]
I_LAST_T = _I["I_LAST_T"]
I_TICKS = _I["I_TICKS"]
I_REJ_INPUTS = _I["I_REJ_INPUTS"]
I_REJ_NBRS = _I["I_REJ_NBRS"]
I_DIVERGED = _I["I_DIVERGED"]
I_DIV_AT = _I["I_DIV_AT"]
I_DIV_WHAT = _I["I_DIV_WHAT"]
I_FF_STARTED = _I["I_FF_STARTED"]
I_DOB_STARTED = _I["I_DOB_STARTED"]
I_SAT_PHI = _I["I_SAT_PHI"]
I_SAT_GAMMA = _I["I_SAT_GAMMA"]
I_SAT_MU = _I["I_SAT_MU"]
I_GUARD_ACTIVE = _I["I_GUARD_ACTIVE"]
I_TH_CLIPPED = _I["I_TH_CLIPPED"]
I_REJOINED_AT = _I["I_REJOINED_AT"]
I_OFF_ALOCAL = _I["I_OFF_ALOCAL"]
I_OFF_BASE = _I["I_OFF_BASE"]
I_N_CHANGES = _I["I_N_CHANGES"]
I_OFF_CHT = _I["I_OFF_CHT"]
I_OFF_DELTA = _I["I_OFF_DELTA"]
I_SYNC_ON = _I["I_SYNC_ON"]
I_SYNC_ACTIVE = _I["I_SYNC_ACTIVE"]
I_SYNC_REJ = _I["I_SYNC_REJ"]
I_REJOIN_PENDING = _I["I_REJOIN_PENDING"]
I_RJ_ACTIVE = _I["I_RJ_ACTIVE"]
I_CROSS_CAPPED = _I["I_CROSS_CAPPED"]
I_RJ_JOINING = _I["I_RJ_JOINING"]

# ---------------------------------------------------------------- O (float64): ControlOutput
_O, O_SIZE = _layout([
    ("O_PHI_C", 1), ("O_GAMMA_C", 1), ("O_MU", 1), ("O_THETA", 1), ("O_THETA_DOT", 1),
    ("O_E", 3), ("O_FT", 3), ("O_U", 3), ("O_U_FB", 3), ("O_U_FF", 3), ("O_FID_FF", 3),
    ("O_W3_NORM", 1), ("O_E_H", 1), ("O_GAMMA_OP", 1), ("O_FF_SHARE", 1),
    ("O_DIVERGED", 1), ("O_DIV_AT", 1), ("O_FIRST_NONFINITE", 1),
    ("O_THETA_SYNC", 1), ("O_AIRSPEED_CORR", 1),
])
O_PHI_C = _O["O_PHI_C"]
O_GAMMA_C = _O["O_GAMMA_C"]
O_MU = _O["O_MU"]
O_THETA = _O["O_THETA"]
O_THETA_DOT = _O["O_THETA_DOT"]
O_E = _O["O_E"]
O_FT = _O["O_FT"]
O_U = _O["O_U"]
O_U_FB = _O["O_U_FB"]
O_U_FF = _O["O_U_FF"]
O_FID_FF = _O["O_FID_FF"]
O_W3_NORM = _O["O_W3_NORM"]
O_E_H = _O["O_E_H"]
O_GAMMA_OP = _O["O_GAMMA_OP"]
O_FF_SHARE = _O["O_FF_SHARE"]
O_DIVERGED = _O["O_DIVERGED"]
O_DIV_AT = _O["O_DIV_AT"]
O_FIRST_NONFINITE = _O["O_FIRST_NONFINITE"]
O_THETA_SYNC = _O["O_THETA_SYNC"]
O_AIRSPEED_CORR = _O["O_AIRSPEED_CORR"]

# Controller kinds (I_KIND) and the names of the divergence check (I_DIV_WHAT, in its order).
KIND_PROPOSED, KIND_BACKSTEPPING, KIND_DOB = 0, 1, 2
KINDS = CONTROLLER_KINDS  # declared once, in the bottom layer (their order is the wire order)
assert KINDS[KIND_PROPOSED] == "proposed" and KINDS[KIND_DOB] == "dob"
NONFINITE_NAMES = ("", "theta", "theta_dot", "e", "ftilde", "u_fb", "esn_reservoir_b", "w3_hat",
                   "e_h", "u_ff", "u")


def new_blocks(extra_f: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A zeroed (F, I) pair with `extra_f` float slots after the fixed part."""
    return np.zeros(F_FIXED + extra_f), np.zeros(I_SIZE, dtype=np.int64)


class FSlot:
    """A property over slot `idx` of the owner's block (attribute `block`: F by default, or any
    other block: the ESN's EF, ControlOutput's O, the inner loop's P and S), read as `cast`."""

    def __init__(self, idx: int, block: str = "F", cast=float):
        self.idx, self.block, self.cast = idx, block, cast

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        return self.cast(getattr(obj, self.block)[self.idx])

    def __set__(self, obj, value):
        getattr(obj, self.block)[self.idx] = value


class ISlot(FSlot):
    """An int property over slot `idx` of the owner's I block."""

    def __init__(self, idx: int, block: str = "I"):
        super().__init__(idx, block, int)


class BSlot(ISlot):
    """A bool property stored as 0/1 in an int or float block."""

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        return bool(getattr(obj, self.block)[self.idx])

    def __set__(self, obj, value):
        getattr(obj, self.block)[self.idx] = 1 if value else 0


def guard_cache(module_file: str, *dispatchers) -> None:
    """`base.kernel_cache.guard_cache` over every source file of the core: a core kernel may read
    the layouts here and in esn.py as compile-time constants, or have another core file's kernel
    compiled into it."""
    from pathlib import Path

    from firmware_py.base.kernel_cache import guard_cache as guard

    guard(module_file, dispatchers, Path(__file__).parent.glob("*.py"))


# ---------------------------------------------------------------- deferred kernels
# paths.py and offsets.py are imported by every process that loads a scenario (the simulator, the
# tools), most of which never run the controller. Importing numba (~0.3 s) and the first call of a
# compiled kernel (LLVM's start, ~0.45 s even from the cache) would be paid by all of them. So
# their kernels are `deferred_kernel`s: until `compile_deferred()` (called by formation.py, the
# compiled step's module, before it imports them) a call runs the function's own Python code —
# the same source, operation for operation — and `compile_deferred()` replaces each module
# global by its numba dispatcher (nopython, cache=True), so the compiled step and every later
# Python call use the compiled kernel.
_DEFERRED: list = []


class _Deferred:
    def __init__(self, fn):
        self.py_func = fn
        self.__name__ = fn.__name__
        self.__doc__ = fn.__doc__
        self.__module__ = fn.__module__
        self.__wrapped__ = fn

    def __call__(self, *args):
        return self.py_func(*args)


def deferred_kernel(fn):
    """Mark `fn` as a compiled-core kernel whose compilation waits for `compile_deferred()`."""
    k = _Deferred(fn)
    _DEFERRED.append(k)
    return k


def compile_deferred() -> None:
    """njit every deferred kernel (once) and rebind it in its module."""
    import sys

    from numba import njit

    by_module: dict[str, list] = {}
    for k in _DEFERRED:
        mod = sys.modules[k.py_func.__module__]
        if isinstance(getattr(mod, k.__name__), _Deferred):
            setattr(mod, k.__name__, njit(cache=True)(k.py_func))
        by_module.setdefault(mod.__file__, []).append(getattr(mod, k.__name__))
    for module_file, dispatchers in by_module.items():
        guard_cache(module_file, *dispatchers)
