"""What a firmware finishes before its first scheduled tick (`Host.prepare`).

Each of these once landed inside the first ticks of every real-time firmware as a deadline
miss (2026-12-17, idle machine): the law's compiled step loaded from numba's cache on its first
call (23–37 ms), the inner loop's (4–7 ms), and the full collection of the start-up heap at the
GC freeze of tick 10 (57–113 ms in `formation timing`).
"""
from __future__ import annotations

import gc
import subprocess
import sys
import textwrap

from hil_tests.support.processes import REPO_ROOT

# A fresh process (the kernels not yet loaded), the real law of each controller kind on a fake
# simulator port: after `Host.prepare` no tick may add a signature to any compiled kernel (an
# added one is a load from the cache, or a compile, inside a tick).
_NO_LOAD_IN_A_TICK = textwrap.dedent("""
    import sys
    from numba.core.registry import CPUDispatcher
    from firmware_py.runtime.app import Host
    from firmware_py.runtime.vehicle import VehicleLoop
    from firmware_py.scenario import load_scenario
    from hil_tests.support.runtime_fakes import FakeClock, FakePort, neighbour, state

    def signatures():
        return {f"{name}.{k}": tuple(v.signatures)
                for name, mod in list(sys.modules.items())
                if name.startswith(("firmware_py", "mavlink_bridge"))
                for k, v in list(vars(mod).items()) if isinstance(v, CPUDispatcher)}

    cases = [("jsbsim-b", {}), ("jsbsim-b", {"controller.kind": "backstepping"}),
             ("jsbsim-b", {"controller.kind": "dob"}), ("paper-b", {})]
    loops, clock = [], FakeClock()
    for name, over in cases:
        sc = load_scenario(name, over or None)
        sim = FakePort()
        loops.append((VehicleLoop(sc, sc.vehicles[0].sysid, clock, sim_port=sim,
                                  gc_mode="never", log=lambda text: None), sim, sc))
    before = signatures()
    Host([l for l, _, _ in loops], clock, "lockstep").prepare()
    loaded = signatures()
    assert sum(map(len, loaded.values())) > sum(map(len, before.values())), \\
        "prepare loaded no kernel"
    for loop, sim, sc in loops:
        loop.start()
        others = [v.sysid for v in sc.vehicles[1:]]
        for k in range(60):
            st = state(loop.sysid, k * 2000)
            st.x_m, st.y_m, st.z_m = sc.vehicles[0].position_m
            sim.push_state(st)
            for s in others:  # valid neighbours from the first tick, then some drop out
                sim.push_neighbour(neighbour(s, 0.5, valid=k < 40 or s != others[0]))
            loop.poll()
            loop.tick(k * 2000)
            clock.advance_us(2000)
        assert loop.ticks == 60 and loop.count.law_rejections == 0
    added = {k: v for k, v in signatures().items() if v != loaded.get(k, ())}
    assert not added, f"kernels loaded inside a tick: {sorted(added)}"
    print("ok")
""")


def test_prepare_loads_every_kernel_a_tick_calls_before_the_first_tick():
    out = subprocess.run([sys.executable, "-c", _NO_LOAD_IN_A_TICK], cwd=REPO_ROOT,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-3000:]


def test_prepare_collects_and_freezes_the_start_up_heap():
    """After `prepare` the start-up heap is in the permanent generation, so the freeze at tick
    `freeze_after` (and every later slice) walks only what the ticks allocated."""
    from firmware_py.runtime.app import Host
    from firmware_py.runtime.vehicle import VehicleLoop
    from hil_tests.support.runtime_fakes import FakeClock, FakePort, scenario

    clock = FakeClock()
    loop = VehicleLoop(scenario(), 1, clock, sim_port=FakePort(), log=lambda text: None)
    try:
        Host([loop], clock, "lockstep").prepare()
        assert loop.gc.frozen and not gc.isenabled()
        assert gc.get_freeze_count() > 10_000
    finally:
        loop.gc.restore()
    assert gc.isenabled()
