"""The offline tools, run on a laptop as on the rig: `rodfeed pose` (`geometry`), `calibrate`
(`calibration`), `predict` (`prediction`), `sign-model` (`signing`), and `replay` (a CAN
log through the live path). `rodfeed fit` is `gateway.shared.fitting`, which the daemon's
refit runs too.
"""
