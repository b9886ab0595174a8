"""The disk schemes (power diagram, AWGV): cells and laws by the polar envelope engine.

The calls the rest of the core and its users make; the engine's tables stay in envelope.py:
- disk_state: one iteration (cells, laws (7)/(15), H, metrics) as a CoverageState;
- disk_cells / DiskCells: the r-limited or full cells, exact masses; power_cells,
  power_r_limited_cells, awgv_cells, awgv_r_limited_cells: the cells as polygons;
- disk_law, objective, angular_samples: ∂H/∂q_i, H, and the angular resolution for φ;
- awgv_semi_axis: a_ij of the AWGV branch; disk_polygon: a sensing disk as a polygon.
"""
from common.coverage.disk.cells import (DiskCells, awgv_cells, awgv_r_limited_cells, awgv_semi_axis, disk_cells,
                                        power_cells, power_r_limited_cells)
from common.coverage.disk.envelope import disk_polygon
from common.coverage.disk.law import angular_samples, disk_law, disk_state, objective

__all__ = ["DiskCells", "angular_samples", "awgv_cells", "awgv_r_limited_cells", "awgv_semi_axis", "disk_cells",
           "disk_law", "disk_polygon", "disk_state", "objective", "power_cells", "power_r_limited_cells"]
