"""The topics of a recording, their schemas and what they carry (the contract between recorder and readers)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Topic:
    name: str
    schema: str  # schema title
    description: str


OPERATOR_HAND = Topic("/operator/hand", "teleop.OperatorHand", "the operator's hand as received (protocol map)")
SETPOINT = Topic("/twin/setpoint", "teleop.TwinSetpoint", "the twin's 13-joint set-point, every 120 Hz tick")
ROBOT_STATE = Topic("/robot/state", "teleop.RobotState", "robot feedback: q, dq, motor values, forces (30 Hz)")
HAPTICS = Topic("/glove/haptics", "teleop.HapticCommand", "fingertip forces and glove duty sent (30 Hz)")
TF = Topic("/tf", "foxglove.FrameTransforms", "the measured robot's link poses (30 Hz), for the 3D panel")
# Noise-injected demonstrations (DART; policy.scripted): what the demonstrator meant, without the noise that
# /twin/setpoint (what was sent) carries. What training learns where present (policy.dataset).
EXPERT_ACTION = Topic("/demo/expert_action", "teleop.TwinSetpoint",
                      "noise-injected demonstrations: the demonstrator's intended set-point, what training learns")
POLICY_ACTION = Topic("/policy/action", "teleop.PolicyAction", "the policy's action chunks as accepted")
CONTROL = Topic("/control/events", "teleop.ControlEvent", "changes of control source and holder (interventions)")
STATUS = Topic("/server/status", "teleop.ServerStatus", "rates, latencies and counters (1 Hz)")
EPISODE = Topic("/episode/events", "teleop.EpisodeEvent", "episode start / label / stop")
ROBOT_DESCRIPTION = Topic("/robot_description", "std_msgs/String", "the robot's URDF (once, at the start)")


def camera_topic(name: str) -> Topic:
    return Topic(f"/camera/{name}", "foxglove.CompressedImage", f"the {name} camera, JPEG")
