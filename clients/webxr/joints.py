"""The 25 joints of a WebXR `XRHand` (WebXR Hand Input Module, the same set and order as OpenXR's hand joints
without the palm), and the chains the finger math walks.

Joint poses come in the session's reference space (+X right, +Y up, -Z forward, metres, quaternion x, y, z, w).
Each joint's -Z axis points along its bone toward the fingertip and +Y out of the back of the hand.
"""

from __future__ import annotations

JOINT_NAMES: tuple[str, ...] = (
    "wrist",
    "thumb-metacarpal", "thumb-phalanx-proximal", "thumb-phalanx-distal", "thumb-tip",
    "index-finger-metacarpal", "index-finger-phalanx-proximal", "index-finger-phalanx-intermediate",
    "index-finger-phalanx-distal", "index-finger-tip",
    "middle-finger-metacarpal", "middle-finger-phalanx-proximal", "middle-finger-phalanx-intermediate",
    "middle-finger-phalanx-distal", "middle-finger-tip",
    "ring-finger-metacarpal", "ring-finger-phalanx-proximal", "ring-finger-phalanx-intermediate",
    "ring-finger-phalanx-distal", "ring-finger-tip",
    "pinky-finger-metacarpal", "pinky-finger-phalanx-proximal", "pinky-finger-phalanx-intermediate",
    "pinky-finger-phalanx-distal", "pinky-finger-tip",
)
N_JOINTS = len(JOINT_NAMES)  # 25
WRIST = 0
THUMB_TIP = 4
INDEX_TIP = 9
# Joint indices along each digit, base to tip, in FINGERS order (thumb, index, middle, ring, pinky). The thumb has
# no intermediate phalanx: its chain is metacarpal, proximal, distal, tip.
CHAINS: tuple[tuple[int, ...], ...] = (
    (1, 2, 3, 4),
    (5, 6, 7, 8, 9),
    (10, 11, 12, 13, 14),
    (15, 16, 17, 18, 19),
    (20, 21, 22, 23, 24),
)
FINGERTIPS: tuple[int, ...] = tuple(c[-1] for c in CHAINS)  # (4, 9, 14, 19, 24)
