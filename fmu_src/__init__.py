"""The MPC avoidance controller library and the FMI adapters.

The library modules (SDC model, discretisation, QP, guidance, controller) are plain
Python and are unit-tested without FMI. The ``*_fmu.py`` modules are thin
pythonfmu adapters: a variable table and ``do_step``, no maths.
"""
