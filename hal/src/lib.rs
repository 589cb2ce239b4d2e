//! Hardware abstraction layer: vehicle state in, rotor-thrust or rate+thrust commands out,
//! over MAVLink to a flight controller or to `sim`. It arrives with its issue.
