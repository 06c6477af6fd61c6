"""The motor driver: velocity commands to ODrive CANSimple wheel axes, wheel odometry back.

Functional core (no sockets, threads or clocks; time is passed in):
- kinematics.WheelMapping: body twist ↔ motor turns/s (gear ratio, mounting direction);
- shaping.CommandShaper: velocity/motor/acceleration limits and the command timeout;
- supervisor.AxisSupervisor: bring-up, confirmation, faults and recovery of one axis;
- odometry.WheelOdometry: pose from encoder positions;
- core.DriverCore: all of the above, plus the e-stop latch, as frames in and frames out.

Shell: can_link.CanLink (a python-can bus that survives faults), node.MotorDriverProcess
(the `motor_driver` Zenoh node), can_check (`objservo can-check`), bench
(`objservo bench driver`).  config.load_config reads and checks the TOML file.
"""
