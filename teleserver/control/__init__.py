"""Control-side policy between the twin and the robot driver (safety filtering, command arbitration).

Import the submodules directly, e.g. `from teleserver.control.safety import SafetyFilter`.
"""
