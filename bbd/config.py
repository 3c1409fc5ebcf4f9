"""Daemon and robot files (TOML) decoded into strict msgspec Structs.

HARDWARE SECTION (written first as the contract between the runtime and the
drivers; the rest of the robot file model is added around it).
"""

from __future__ import annotations

import msgspec


class BusConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """``[buses.<name>]``: one serial port, one I2C device or one simulation.

    Example::

        [buses.arm]
        driver = "feetech"
        port = "/dev/ttyUSB0"
        baudrate = 1_000_000
        rate_hz = 100
    """

    driver: str  # feetech, dynamixel, pca9685, mujoco
    port: str = ""  # serial device, or I2C bus ("/dev/i2c-1" or "1")
    baudrate: int = 1_000_000
    rate_hz: float = 100.0
    stall_ticks: int = 3  # watchdog: a tick this many periods late is a fault
    retries: int = 2  # transient failures retried within one tick
    degraded_after: int = 3  # consecutive failed ticks before `degraded`
    down_after: float = 1.0  # seconds of failed ticks before `down` (bus restarts)
    timeout_ms: float = 5.0  # status packet timeout for serial buses
    # PCA9685
    address: int = 0x40
    frequency: float = 50.0  # PWM Hz
    osc_hz: float = 25_000_000.0  # calibrate per board
    # Dynamixel: the servo's own Bus Watchdog, in ms (0 = off), armed at arm time
    bus_watchdog_ms: int = 100


class ActuatorConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """``[actuators.<name>]``: one servo (or PWM channel) driving one joint.

    Example::

        [actuators.shoulder_pan]
        bus = "arm"
        joint = "shoulder_pan"
        id = 1
        model = "sts3215"
        zero = 2048
    """

    bus: str
    joint: str
    id: int  # servo id, or PCA9685 channel
    model: str = ""
    zero: int | None = None  # ticks at joint zero; None = the model's centre
    reverse: bool = False
    # PCA9685: pulse widths (µs) at the joint's lower and upper limit
    min_us: float = 1000.0
    max_us: float = 2000.0
    # position servo gains, used by the simulation and drivers that take them
    kp: float | None = None
    kv: float | None = None


class SimulationConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """``[simulation]``: what `bbd --sim` runs in place of the hardware buses.

    Example::

        [simulation]
        engine = "mujoco"
        mjcf = "so101.xml"      # optional; generated from the topology otherwise
    """

    engine: str = "mujoco"
    mjcf: str | None = None  # relative to the robot file
    timestep: float = 0.002  # s, physics step of a generated model
    rate_hz: float = 100.0  # bus rate of the simulated bus
    kp: float = 20.0  # default position-servo gain (N·m/rad) of generated actuators
    kv: float = 0.5  # default damping gain (N·m·s/rad)
