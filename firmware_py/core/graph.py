"""Communication graph: symmetric adjacency a_ij(σ(t)), Laplacian L = D − A, switching signal σ.

σ starts at `graph.initial`; the scheduled switches (`switch_t_s`, `switch_to`) are applied by
`update(time_usec)` when their time comes, through `request_switch`. A switch is refused, and
counted in `refused_switches`, when less than `dwell_s` has passed since the previous switch (the
dwell-time condition that keeps a switched Lyapunov argument valid). A refused scheduled switch is
dropped, not deferred: the topology stays as it is and the count tells the scenario author. The
first switch is always allowed (the start is not a switching instant).
"""
from __future__ import annotations

import numpy as np


class SwitchingGraph:
    def __init__(self, graph_section, n_vehicles: int):
        topo = np.asarray(graph_section.topologies, dtype=np.float64)
        if topo.ndim != 3 or topo.shape[1:] != (n_vehicles, n_vehicles):
            raise ValueError(f"graph.topologies: expected K matrices {n_vehicles}x{n_vehicles}")
        if not np.allclose(topo, np.transpose(topo, (0, 2, 1))) or (topo < 0).any():
            raise ValueError("graph.topologies: adjacency matrices must be symmetric, non-negative")
        self.n = n_vehicles
        self.topologies = topo
        self.initial = int(graph_section.initial)
        self.dwell_us = int(round(float(graph_section.dwell_s) * 1e6))
        self.switch_t_us = tuple(int(round(t * 1e6)) for t in graph_section.switch_t_s)
        self.switch_to = tuple(int(k) for k in graph_section.switch_to)
        self.reset()

    def reset(self) -> None:
        self.index = self.initial
        self.adjacency = self.topologies[self.index]
        self.refused_switches = 0
        self.accepted_switches = 0
        self._last_switch_us: int | None = None
        self._next = 0  # next scheduled switch

    def request_switch(self, index: int, time_usec: int) -> bool:
        """Switch to topology `index` now; False (and counted) if the dwell time has not passed."""
        if not 0 <= index < len(self.topologies):
            raise ValueError(f"topology index {index} out of range 0..{len(self.topologies) - 1}")
        if self._last_switch_us is not None and time_usec - self._last_switch_us < self.dwell_us:
            self.refused_switches += 1
            return False
        self.index = index
        self.adjacency = self.topologies[index]
        self._last_switch_us = time_usec
        self.accepted_switches += 1
        return True

    def update(self, time_usec: int) -> int:
        """Apply the scheduled switches whose time has come; return the topology index σ(t)."""
        while self._next < len(self.switch_t_us) and time_usec >= self.switch_t_us[self._next]:
            self.request_switch(self.switch_to[self._next], time_usec)
            self._next += 1
        return self.index

    def laplacian_into(self, out: np.ndarray) -> np.ndarray:
        """L = D − A of the current topology, written into out (N×N)."""
        a = self.adjacency
        np.negative(a, out=out)
        for i in range(self.n):
            out[i, i] = float(a[i].sum()) - a[i, i]
        return out
