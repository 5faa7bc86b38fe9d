"""Camera rays traced as the package's render loop traces them: started where the camera's
horizon table (:mod:`mi_heightfield.horizon`) says they may first meet the field. Shared
by the benchmarks that time camera rays (``frames``, ``scaling``)."""

import time

import numpy as np
import drjit as dr


class ViewedQueries:
    """A field's closest-hit queries of camera rays as the render loop traces them: started
    at the horizon table of the camera's ``view`` (:mod:`mi_heightfield.horizon`), made
    before the timed calls, as the render loop makes it before a render."""

    def __init__(self, field, view):
        self.field, self.view = field, view
        field.horizon_table(view)

    def ray_intersect_preliminary(self, ray, coherent=False, active=True):
        return self.field.ray_intersect_preliminary(ray, active=active, view=self.view)

    def trace(self, ray, active=True, any_hit=False):
        return self.field.trace(ray, active, any_hit=any_hit, view=self.view)


def table_build(shape, view, repeats=5):
    """``(milliseconds, bytes)`` of making ``view``'s horizon table over ``shape``: the
    median of ``repeats`` builds after a first one (which compiles its kernels)."""
    seconds = []
    for _ in range(repeats + 1):
        start = time.perf_counter()
        table = view.table(shape.mipmap, shape.grid_from_world64)
        dr.sync_thread()
        seconds.append(time.perf_counter() - start)
    return 1e3 * float(np.median(seconds[1:])), table.nbytes
