"""amb_loop: the one closed loop of the cores (no rclpy) and what runs on it.

- :mod:`amb_loop.closed_loop`: `ClosedLoop` (plant, sensors, the controller side, the actuator
  side; hooks for signals, injection and faults) and its `LoopRecord` (the one time convention);
- :mod:`amb_loop.sim`: `amb sim` scenarios, step metrics, the stability range;
- :mod:`amb_loop.operation`: lift-off, landing, faults, the CNC demo program.
"""
