"""The hybrid 1D-2D model of Appendix A (see :mod:`jslug.hybrid.model` for the model and
:mod:`jslug.hybrid.part` for how it plugs into the step)."""
from .model import HYBRID_OVERFLOW, HybridSpec, HybridState, Probes, inner_window, layer_fit, layers, merge, \
    repartition, separation_points, strips, coupling_rows, transverse, HybridNeeded  # noqa: F401
