"""The physics floor: numba kernels only (state, controls, frames, mass, propulsion, gear,
integrators, sensors, the equations of motion), with the environment (``environment/``)
and the aerodynamic models (``aero/``). Imports nothing above it."""
