"""Commissioning a rig: `plan` (plan, simulate, evaluate poses), `report` (`evaluate
--report`'s page, the only place that draws with matplotlib), and `rodfeed commission`:
`guide` (the guide's pure core), `session` (its session against a running gateway),
`tui` (the terminal).
"""
