"""The NLP solvers of `kdto.solve`."""
