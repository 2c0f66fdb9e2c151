"""Pure numerical core: numpy, scipy and numba only; no rclpy, no plotting, no I/O."""
