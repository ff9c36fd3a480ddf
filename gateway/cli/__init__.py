"""The `rodfeed` command line (interfaces §2): `main` runs a command, `parser` is its grammar
(one function per command), `command` is `rodfeed command` (one MQTT command and its
result), `progress` and `terminal` draw bars and tables for a person at a terminal.
"""
