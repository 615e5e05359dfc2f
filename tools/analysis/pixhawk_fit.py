"""Does one tick fit a Pixhawk? Multiply-accumulates and state memory at a reservoir size.

Counted from the sizes of the arrays the core allocates (`esn.esn_sizes`, from which `CriticESN`
allocates its blocks: the CSR `nnz`, Ŵ3's shape, the bytes held; no reservoir is drawn, since
drawing the 1000-unit one and solving for its spectral radius took 1.1 s of CPU in every
firmware's stop report), per tick of `CriticESN.advance` + `evaluate`:

    reservoir matvec [W1 W2] z          nnz
    rank-one update Ŵ3 += a zᵀ          6 (6+n)
    reservoir step b (two scalings)     2 n
    projection ‖Ŵ3‖_F                   6 (6+n)
    M = Ŵ3 z, ‖Ŵ3‖_F again, ‖z‖²        6 (6+n) + 6 (6+n) + (6+n)
    M-ODE sub-steps (6-vector maths)    SUBSTEP_MAC · substeps
    backstepping, G⁻¹, commands         LAW_FIXED_MAC
    inner loop                          INNER_MAC

Target: the paper's Pixhawk class, a 216 MHz Cortex-M7 (STM32F7, FPv5 FPU) with 512 KB of RAM
(of which PX4 itself needs well over half). Cycle estimate: CYCLES_PER_SPARSE_MAC for the CSR
matvec (index load, gather, value load, fused multiply-add), CYCLES_PER_DENSE_MAC for the rest;
memory for float32 values + int16 column indices (what a port to the M7 would use) as well as the
float64 + int32 layout of this Python core.
"""
from __future__ import annotations

from firmware_py.base.constants import TICK_US
from firmware_py.core.esn import esn_sizes
from firmware_py.scenario import Section

CPU_HZ = 216_000_000
RAM_BYTES = 512 * 1024

CYCLES_PER_SPARSE_MAC = 4
CYCLES_PER_DENSE_MAC = 2
SUBSTEP_MAC = 150
LAW_FIXED_MAC = 300
INNER_MAC = 40


def tick_cost(esn_section, reservoir: int | None = None) -> dict:
    """MACs, cycles, time and memory of one tick for the ESN of `esn_section` (size overridable).
    Counted from the sizes alone, so cheap enough to need no cache."""
    values = esn_section.as_dict() if hasattr(esn_section, "as_dict") else dict(esn_section)
    if reservoir is not None:
        values["reservoir"] = int(reservoir)
    sec = Section("esn", values)
    size = esn_sizes(int(sec.reservoir), float(sec.density))
    n = size.n
    w = 6 * size.m  # Ŵ3: 6 × (6+n)
    sparse = size.nnz
    dense = w + 2 * n + w + w + w + size.m + SUBSTEP_MAC * int(sec.substeps) + LAW_FIXED_MAC \
        + INNER_MAC
    cycles = sparse * CYCLES_PER_SPARSE_MAC + dense * CYCLES_PER_DENSE_MAC
    # float32 + int16 layout: values, column indices, row pointers (int32), Ŵ3, z, drive, buffers
    m7_bytes = sparse * (4 + 2) + (n + 1) * 4 + w * 4 + (size.m * 3 + n) * 4
    return {"reservoir": n, "nnz": sparse, "w3_shape": (6, size.m),
            "mac": sparse + dense, "cycles": cycles, "m7_us": cycles / CPU_HZ * 1e6,
            "m7_tick_share": cycles / CPU_HZ * 1e6 / TICK_US,
            "python_bytes": size.storage_bytes, "m7_bytes": m7_bytes,
            "m7_ram_share": m7_bytes / RAM_BYTES}


def fit_lines(scenario, sizes=(100, 1000)) -> list[str]:
    lines = []
    own = int(scenario.esn.reservoir)
    for n in sorted(set(sizes) | {own}):
        c = tick_cost(scenario.esn, n)
        verdict = ("fits" if c["m7_tick_share"] <= 0.5 and c["m7_ram_share"] <= 0.25 else
                   "does NOT fit" if c["m7_ram_share"] > 1 or c["m7_tick_share"] > 1 else
                   "tight")
        lines.append(f"pixhawk n={n}{'*' if n == own else ''}: {c['mac']} MAC/tick "
                     f"(nnz {c['nnz']}, W3 {c['w3_shape'][0]}x{c['w3_shape'][1]}), "
                     f"~{c['m7_us']:.0f} us on a 216 MHz M7 ({100 * c['m7_tick_share']:.0f}% of "
                     f"the tick); state {c['m7_bytes'] / 1024:.0f} KB f32 "
                     f"({100 * c['m7_ram_share']:.0f}% of 512 KB), {c['python_bytes'] / 1024:.0f} "
                     f"KB here: {verdict}")
    return lines
