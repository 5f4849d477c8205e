"""6-DoF rigid-body UAV plant: parameters, state layout, dynamics and integrators.

This package depends on numpy only. It knows nothing about FMI or OSQP, so the
controller, the FMU adapters, the master and the tests can all import the one
definition of the state layout and the dynamics.
"""
