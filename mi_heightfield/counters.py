"""Event counters of the traversal: where its iterations go, per lane and per SIMD packet.

:func:`mi_heightfield.traversal.traverse` adds to a :class:`TraversalCounters` when one is
passed as ``counters=``; the counting is compiled in only then, so the kernels that trace
and render never carry it. Two kinds of counts:

* **lane events**: what each ray's iteration did at its node, by level: a cell visit that
  hit or missed, a refinement (the descent into a node's children), a step up because the
  parent changes, a climb because a rising ray cleared the parent (see the traversal's
  docstring), or a step to a sibling; and the cells that went on to the float64 solve.
* **packet events**: a packet of ``width`` consecutive rays loops until its last lane is
  done and runs a branch (the cell visit, the float64 solve) when any of its lanes needs
  it, so its time follows how many of its iterations ran each branch, not the lanes' sums.
  The lanes of each event are counted per packet and iteration in a table of ``packets x
  MAX_ITERATIONS`` entries, for ``PROFILED_PACKETS`` packets evenly spread over the rays
  (neighbouring pixels' rays form a packet, and the image's rows differ).
"""

from dataclasses import dataclass

import numpy as np
import drjit as dr
import mitsuba as mi

OUTCOMES = ('cell hit', 'cell miss', 'refine', 'up', 'climb', 'sibling')
PACKET_EVENTS = ('iteration', 'cell visit', 'float64 solve')
MAX_ITERATIONS = 1024  # later iterations of a packet count as its last
PROFILED_PACKETS = 4096


@dataclass
class TraversalCounters:
    """Counts one :func:`traverse` call adds to (``mi.UInt32`` arrays on the device)."""
    levels: int          # mipmap levels + 1 (the rows of ``outcomes``)
    width: int           # lanes per packet (the kernels' vector width)
    rays: int
    outcomes: mi.UInt32  # [level * len(OUTCOMES) + outcome]: lane iterations
    packets: mi.UInt32   # [(profiled packet * MAX_ITERATIONS + iteration) * 3 + event]: lanes
    stride: int          # every stride-th packet is profiled

    @staticmethod
    def new(levels, width, rays):
        packets = -(-rays // width)
        stride = -(-packets // PROFILED_PACKETS)
        return TraversalCounters(
            levels, width, rays, dr.zeros(mi.UInt32, levels * len(OUTCOMES)),
            dr.zeros(mi.UInt32, -(-packets // stride) * MAX_ITERATIONS * len(PACKET_EVENTS)),
            stride)

    def begin_iteration(self, on, iteration):
        """Called first in every loop iteration: ``on`` lanes run iteration ``iteration``."""
        packet = dr.arange(mi.UInt32, dr.width(on)) // self.width
        self._counted = packet % self.stride == 0
        self._slot = ((packet // self.stride) * MAX_ITERATIONS
                      + dr.minimum(iteration, MAX_ITERATIONS - 1)) * len(PACKET_EVENTS)
        self._packet_event(0, on)

    def _packet_event(self, event, lanes):
        dr.scatter_add(self.packets, mi.UInt32(1), self._slot + event, lanes & self._counted)

    def outcome(self, on, level, index):
        """``on`` lanes at ``level`` did ``OUTCOMES[index]`` (``index`` per lane)."""
        dr.scatter_add(self.outcomes, mi.UInt32(1),
                       mi.UInt32(level) * len(OUTCOMES) + mi.UInt32(index), on)

    def cell_visit(self, lanes):
        self._packet_event(1, lanes)

    def solve(self, lanes):
        self._packet_event(2, lanes)

    def summary(self):
        """Per-ray means by level and outcome, and the packets' view (NumPy floats)."""
        table = self.packets.numpy().reshape(-1, MAX_ITERATIONS, len(PACKET_EVENTS))
        ran = np.count_nonzero(table, axis=(0, 1))  # packet iterations with each event
        lanes = table.sum(axis=(0, 1))
        return {
            'per_level': self.outcomes.numpy().reshape(self.levels, len(OUTCOMES)) / self.rays,
            'solves': float(lanes[2]) / float(lanes[1]) if lanes[1] else 0.0,  # per cell visit
            'packet_iterations': float(ran[0]) / len(table),
            'cell_share': float(ran[1]) / ran[0], 'cell_lanes': float(lanes[1]) / max(ran[1], 1),
            'solve_share': float(ran[2]) / ran[0], 'solve_lanes': float(lanes[2]) / max(ran[2], 1),
        }
