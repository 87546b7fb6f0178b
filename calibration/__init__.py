"""Cell calibration: F/T sensor bias and tool gravity, tool-tip offset, workpiece frame."""
