"""The vehicle side, below the envs: the motion model, the MAVLink 2 wire, the simulated vehicles.

:mod:`cimorl.sim.dynamics` (``PDDynamics``, which the scenarios step with),
:mod:`cimorl.sim.mavlink_wire` (pymavlink opened with MAVLink 2 framing) and
:mod:`cimorl.sim.mavlink_vehicle` (the simulator ``MAVLinkSwarmEnv`` and its tests fly). Nothing
here imports another cimorl layer, so the envs can build on it without an import cycle.
"""
