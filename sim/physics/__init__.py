"""sim.physics: the simulated quadrotor's body (world NED, body FRD, SI units): a rigid body on SO(3) with four
lagged, saturating rotors, the acceleration-setpoint attitude layer (Lee et al. 2010), the disturbances (wall pull,
random, wind, drag) and the ground; the vehicle parameters in vehicles/*.toml.

Modules: quadrotor.py (`Quadrotor`, what the rest of the simulator uses), params.py (`VehicleParams` from
vehicles/*.toml), rotors.py, attitude.py, disturbances.py, so3.py (rotation arithmetic) and the compiled loop
_kernel.py with its numba switch _kernel_jit.py.

Imports: numpy and numba only (nothing else of sim). Imported by: sim.vehicle (the vehicle builds its
Quadrotor), sim.__main__ (DisturbanceConfig); the autopilot flies a Quadrotor it is given, without importing it.
"""
