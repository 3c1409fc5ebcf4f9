"""PCA9685 16-channel PWM driver for hobby servos over I2C.

Modules: `table` (registers and bits as data), `codec` (prescale, counts,
channel blocks, the frequency-change sequence, pulse calibration; no I/O),
`estimator` (the open-loop position estimate), `bus` (`PCA9685Bus` on
smbus2), `emulator` (`FakePCA9685` and `FakeI2C` at the smbus2 boundary).
"""
