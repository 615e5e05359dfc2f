"""The airspeed hold's step response on the real JSBSim airframe (issue 12: the lag that the
path-parameter coordination's airspeed correction ΔV_i goes through).

    python3 benchmarks/airspeed_step.py [--scenario jsbsim-b] [--step-m-s 0.5] [--seconds 30]
                                        [--set inner_loop.speed_ki=0.06 ...]

One aircraft of the scenario (its vehicle 1), in still air (`disturbance.model = none`), flown by
the firmware's own inner loop (`core.inner_loop.InnerLoop`) with wings level and γ held at the
trim, every 2 ms tick as in the stack. After 40 s of flight (the integrator settles on the trim)
the airspeed reference steps by --step-m-s. Prints the response every second (against the
airspeed at the step), its overshoot, the times to 5 % (the dead time), 63 % and 90 % of the
step and the last time it is outside ±5 % of it, and the time constant of the first-order lag
fitted to the response (least squares on 1 − exp(−t/τ) over the --seconds after the step).
This identifies the airframe and its hold; it is not a figure of any formation controller.
Also printed: the largest altitude change after the step (γ_c is held at the trim and nothing
holds the altitude here: what the energy hold's pitch, `--set inner_loop.tecs_speed_1_s=K`,
trades for speed). Asserts nothing.

Three variants of the hold that the firmware does NOT have, applied here around its loop to test
what would damp it (docs/controller.md, "What would damp the hold"); each is off at 0:
  --ref-filter-s T   the reference reaches the loop through a first-order lag of T s (a reference
                     prefilter, as the firmware's command_filter_s does for φ_c and γ_c); also
                     prints the largest |V − filtered reference|, the error a target that moved
                     with the filtered reference would see
  --accel-gain K     throttle − K·a, a the inertial acceleration along the flight path as the
                     firmware's inner loop estimates it for its energy hold (`InnerLoop.
                     accel_m_s2`: the ground velocity differenced tick to tick, low-passed at
                     0.1 s): rate feedback, as TECS takes V̇ from the accelerometers
  --speed-ff K       throttle + K·(V_ref − V0): the steady throttle per m/s fed forward, so that
                     the integral does no work for a change of the reference
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from firmware_py.base.errors import UserError  # noqa: E402
from firmware_py.base.structs import ActuatorCommand, VehicleState  # noqa: E402
from firmware_py.core.inner_loop import InnerLoop, InnerLoopOutput  # noqa: E402
from firmware_py.scenario import load_scenario, parse_override  # noqa: E402
from sitl.jsbsim_backend import JSBSimBackend  # noqa: E402

SETTLE_S = 40.0


def fly_step(scenario, step_m_s: float, seconds: float, ref_filter_s: float = 0.0,
             accel_gain: float = 0.0, speed_ff: float = 0.0):
    """(t after the step in s, airspeed − the airspeed at the step in m/s) every tick, and the
    largest |V − the filtered reference| after the step (m/s; the step itself without
    --ref-filter-s). The variants are module docstring's, all off at 0."""
    backend = JSBSimBackend(scenario)
    backend.reset()
    v0 = scenario.vehicles[0]
    inner = InnerLoop(scenario.inner_loop, v0.airspeed_m_s,
                      gamma_max_rad=float(scenario.limits.gamma_max_rad),
                      gamma_trim_rad=v0.gamma_rad)
    out = InnerLoopOutput()
    st = VehicleState()
    cmds = [ActuatorCommand(s) for s in backend.sysids]
    for c, trim in zip(cmds, backend.trim_cmd.tolist()):
        c.aileron, c.elevator, c.throttle, c.rudder = trim
    dt_us = backend.tick_us
    ticks_settle = int(SETTLE_S * 1e6 / dt_us)
    ticks = ticks_settle + int(seconds * 1e6 / dt_us)
    dt_s = dt_us * 1e-6
    series = []
    dz = []  # altitude after the step against the altitude at it (m): what pitch paid
    z_at_step = math.nan
    v_at_step = math.nan
    ref_m_s = ref_f_m_s = v0.airspeed_m_s
    worst_lag_m_s = 0.0
    for k in range(ticks):
        backend.write_state(0, st)
        if k == ticks_settle:
            ref_m_s = v0.airspeed_m_s + step_m_s
            v_at_step = st.airspeed_m_s
            z_at_step = float(backend.truth[0, 2])
        if ref_filter_s > 0.0:
            ref_f_m_s += (ref_m_s - ref_f_m_s) * (dt_s / (ref_filter_s + dt_s))
        else:
            ref_f_m_s = ref_m_s
        inner.airspeed_ref_m_s = ref_f_m_s
        if inner.update(dt_us, 0.0, v0.gamma_rad, st, out) != 0:
            raise SystemExit(f"airspeed_step: the inner loop rejected the state at tick {k}")
        throttle = (out.throttle - accel_gain * inner.accel_m_s2
                    + speed_ff * (ref_m_s - v0.airspeed_m_s))
        c = cmds[0]
        c.aileron, c.elevator, c.throttle, c.rudder = (out.aileron, out.elevator,
                                                       min(1.0, max(0.0, throttle)), out.rudder)
        backend.step(dt_us, cmds)
        if backend.fault is not None:
            raise SystemExit(f"airspeed_step: the simulator stopped: {backend.fault}")
        if k >= ticks_settle:
            dv = backend.truth[0, 5] - v_at_step
            series.append(((k + 1 - ticks_settle) * dt_s, dv))
            dz.append(float(backend.truth[0, 2]) - z_at_step)
            worst_lag_m_s = max(worst_lag_m_s, abs(dv - (ref_f_m_s - v0.airspeed_m_s)))
    return series, worst_lag_m_s, dz


def fit_lag_s(series, step_m_s: float) -> float:
    """τ of step·(1 − e^(−t/τ)) nearest the response in least squares (golden-section search)."""
    def cost(tau):
        return sum((dv - step_m_s * (1.0 - math.exp(-t / tau))) ** 2 for t, dv in series)
    lo, hi = 0.05, 60.0
    g = (math.sqrt(5.0) - 1.0) / 2.0
    a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    for _ in range(80):
        if cost(a) < cost(b):
            hi = b
        else:
            lo = a
        a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    return 0.5 * (lo + hi)


def first_time(series, level: float) -> float:
    return next((t for t, dv in series if dv >= level), math.nan)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="jsbsim-b")
    ap.add_argument("--step-m-s", type=float, default=0.5)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--ref-filter-s", type=float, default=0.0, metavar="T")
    ap.add_argument("--accel-gain", type=float, default=0.0, metavar="K")
    ap.add_argument("--speed-ff", type=float, default=0.0, metavar="K")
    args = ap.parse_args(argv)
    if not (args.step_m_s > 0.0 and args.seconds > 0.0):
        ap.error("--step-m-s and --seconds must be > 0")
    for name in ("ref_filter_s", "accel_gain", "speed_ff"):
        if not (getattr(args, name) >= 0.0 and math.isfinite(getattr(args, name))):
            ap.error(f"--{name.replace('_', '-')} must be a finite number >= 0")
    overrides = {"disturbance.model": "none"}
    try:
        overrides.update(parse_override(s) for s in args.set)
        scenario = load_scenario(args.scenario, overrides)
    except UserError as e:
        raise SystemExit(f"airspeed_step: {e}") from None
    if scenario.scenario.backend != "jsbsim":
        raise SystemExit(f"airspeed_step: {args.scenario} flies the kinematic model, which holds "
                         "the airspeed without a loop; give a jsbsim scenario")
    series, worst_lag_m_s, dz = fly_step(scenario, args.step_m_s, args.seconds, args.ref_filter_s,
                                     args.accel_gain, args.speed_ff)
    il = scenario.inner_loop
    variants = "".join(f", {flag} {v:g} (not in the firmware)" for flag, v in (
        ("--ref-filter-s", args.ref_filter_s), ("--accel-gain", args.accel_gain),
        ("--speed-ff", args.speed_ff)) if v > 0.0)
    print(f"{args.scenario}, {scenario.jsbsim.aircraft}, V0 {scenario.vehicles[0].airspeed_m_s:g} "
          f"m/s, step +{args.step_m_s:g} m/s, speed kp {il.speed_kp:g} ki {il.speed_ki:g}, "
          f"energy hold {f'kv {il.tecs_speed_1_s:g} 1/s' if il.tecs_speed_1_s > 0 else 'off'}"
          + variants)
    every = max(1, len(series) // int(args.seconds))
    for t, dv in series[every - 1::every]:
        print(f"  t = {t:5.1f} s  ΔV = {dv:+.3f} m/s  ({dv / args.step_m_s:6.1%})")
    peak = max(dv for _, dv in series)
    outside = [t for t, dv in series if abs(dv - args.step_m_s) > 0.05 * args.step_m_s]
    print(f"overshoot {peak / args.step_m_s - 1.0:.1%}, "
          f"last outside ±5 %: {max(outside, default=0.0):.1f} s, "
          f"5 %: {first_time(series, 0.05 * args.step_m_s):.2f} s, "
          f"63 %: {first_time(series, 0.632 * args.step_m_s):.2f} s, "
          f"90 %: {first_time(series, 0.9 * args.step_m_s):.2f} s, "
          f"fitted first-order lag τ = {fit_lag_s(series, args.step_m_s):.2f} s")
    print(f"largest |V − the reference the loop was given|: {worst_lag_m_s:.3f} m/s "
          f"({worst_lag_m_s / args.step_m_s:.0%} of the step)")
    print(f"altitude after the step (γ_c held at the trim, no altitude loop): largest "
          f"|Δz| {max(map(abs, dz)):.2f} m, Δz at the end {dz[-1]:+.2f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
