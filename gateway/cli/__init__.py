"""The `rodfeed` command line (interfaces §2): `main` runs a command, `parser` is its grammar
(one function per command), `command` is `rodfeed command` (one MQTT command and its
result), `progress` draws the progress bars of a fit or a plan at a terminal.
"""
