"""dynamixel bus driver."""
