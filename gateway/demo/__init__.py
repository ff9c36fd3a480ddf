"""The rehearsal programs: `rodfeed demo --worked-example` (`worked`), `rodfeed demo` (`live`:
simulated rig, virtual CAN, fake robot, the daemon) and `rodfeed sim-rig` (`sim_rig`:
the simulated rig as a process of its own); `terminal` draws their tables.
"""
