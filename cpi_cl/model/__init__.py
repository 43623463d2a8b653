"""The physical model: detector axes and pixel geometry, length units, interpolation
stencils, the optics models and their refocus plans, the per-plane output grids and
the sparse per-axis resampling weights.

May import: :mod:`cpi_cl.errors`, :mod:`cpi_cl.system`.
"""
