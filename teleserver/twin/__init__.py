"""The digital twin: placo IK toward the operator's target (`ik`) and the operator-to-robot mapping (`mapping`).

Import the submodules directly (`from teleserver.twin.ik import TwinIK`); `mapping` does not need placo.
"""
