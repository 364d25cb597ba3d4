"""sim: a MAVLink-speaking quadrotor simulator (never imports `offboard`)."""
