"""The batched solver: input checks, lanes, the implicit-explicit integrator, peak tracking,
the adjoint, ensembles over devices, the program store, and the public `simulate`, `peaks` and
`crash_metrics`. It imports the model (`jaxcrash._model`) and shared helpers only."""
