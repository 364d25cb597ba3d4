"""Tube MPC design and controllers: pure computation, no I/O, no MAVLink."""
