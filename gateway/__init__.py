"""The rodfeed service: its command line (`gateway.cli`), the offline commands
(`gateway.offline`) and, later, the composition root of the daemon.

Errors raised here for the user are `gateway.offline.BadInputError`
(a `compensation.InputError`); everything else is translated by `gateway.cli`
into an exit status and one line on stderr.
"""
