"""Application layer: the CLI, the launcher of ``gridswarm run``, the in-process reference, replay,
the closed-loop analysis that joins plant and agent laws, and the benchmarks. May import every
layer; no layer imports it."""
