"""The simulated rig: where the rod really must go (`truth`), how the rig moves
(`motion`), its encoders (`sensors`), what it is scripted to do and what goes wrong
(`faults`), the CAN traffic it makes (`traffic`, pure), that traffic played live over
a bus (`live`, with its encoders as CANopen slaves: `canopen_nodes`), and candump logs
of it (`candump`)."""
