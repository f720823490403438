"""The table's hardware boundary: the driver contract, calibration and the safety layer below
ROS (`amb_hardware.interface`), the example UDP transport to an I/O board (`frames`, `udp`), and
its implementations over the plant simulator (`sim`, `emulator`).  No rclpy except in `node`."""
