"""mujoco bus driver."""
