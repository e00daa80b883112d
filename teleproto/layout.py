"""The wire layout of the robot vectors every message carries: what a client must know, no robot model needed.

A joint vector is the xArm7's 7 arm joints (joint1..joint7, base to wrist) then the Inspire hand's 6 actuated
joints in HAND_JOINT_NAMES order, radians; per-finger vectors (forces, flexion, brake duty) are in FINGERS order.
The robot models in teleserver.robot take these from here, so the model and the wire cannot disagree.
"""

FINGERS = ("thumb", "index", "middle", "ring", "pinky")
HAND_JOINT_NAMES = (  # the Inspire hand's actuated joints, the last 6 entries of a joint vector
    "thumb_yaw_joint",
    "thumb_pitch_joint",
    "index_proximal_joint",
    "middle_proximal_joint",
    "ring_proximal_joint",
    "pinky_proximal_joint",
)
N_ARM_JOINTS = 7
N_FINGERS = len(FINGERS)  # 5
N_HAND = len(HAND_JOINT_NAMES)  # 6
N_JOINTS = N_ARM_JOINTS + N_HAND  # 13
