"""Small-signal analysis of the plant (thesis Ch. 3 §3.2-3.3, §A.3.2-A.3.3, App. B, §2.7.2): the
exact state-space linearisation of the model, modal analysis, state relevance (RC), linear
model-order reduction and Padé delay blocks."""

from .modal import (
    ModalResult,
    eigenvalue_sensitivity,
    modes,
    parameter_sensitivity,
    participation,
    phase_magnitude,
    root_locus,
)
from .pade import pade, pade3, pade_coefficients, series_delay
from .reduction import (
    Reduced,
    accumulated_relevance,
    balanced_reduce,
    modal_reduce,
    residualise,
    select_by_threshold,
    truncate,
)
from .relevance import (
    Balanced,
    RelevanceResult,
    balanced_realization,
    eig_order,
    gramians,
    hankel_singular_values,
    relevance,
)
from .statespace import StateSpace, injection_buses_admissible, linearize

__all__ = [
    "Balanced",
    "ModalResult",
    "Reduced",
    "RelevanceResult",
    "StateSpace",
    "accumulated_relevance",
    "balanced_realization",
    "balanced_reduce",
    "eig_order",
    "eigenvalue_sensitivity",
    "gramians",
    "hankel_singular_values",
    "injection_buses_admissible",
    "linearize",
    "modal_reduce",
    "modes",
    "parameter_sensitivity",
    "pade",
    "pade3",
    "pade_coefficients",
    "participation",
    "phase_magnitude",
    "relevance",
    "residualise",
    "root_locus",
    "select_by_threshold",
    "series_delay",
    "truncate",
]
