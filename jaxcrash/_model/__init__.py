"""The crash model: parameters, equations of motion, semi-active control, what a solve reports
(observables, energy, peaks, statuses), histories and crash metrics. Pure functions of a state
and parameters; it imports no other layer of the package."""
