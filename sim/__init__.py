"""The bundled quadrotor simulator: pure physics and PX4-like modes, MAVLink endpoints over UDP."""
