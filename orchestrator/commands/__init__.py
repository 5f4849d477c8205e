"""Optional ``uavmpc`` sub-commands, one module each.

A module here defines ``COMMANDS`` (the sub-command names it handles),
``register(subparsers)`` (adds its parsers) and ``main(args) -> int``. The CLI
discovers the modules; nothing else needs editing to add one.
"""
