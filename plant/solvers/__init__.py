"""Time integrators and algebraic solvers for the plant DAE."""
