"""The simulated rig: ground truth, and (later) encoder and PLC traffic."""
