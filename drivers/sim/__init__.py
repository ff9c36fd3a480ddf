"""The simulated rig: where the rod really must go (`truth`), how the rig moves
(`motion`), its encoders (`sensors`), what it is scripted to do and what goes wrong
(`faults`), the CAN traffic it makes (`traffic`), and candump logs of it (`candump`)."""
